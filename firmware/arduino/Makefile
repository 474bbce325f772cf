# Camera-node firmware, built with arduino-mk for the Arduino UNO:
#   make -C firmware/arduino            -> build-uno/wmsn_node.elf / .hex, prints avr-size
#   make -C firmware/arduino upload     -> flash over /dev/ttyACM0 (MONITOR_PORT=... to change)
#   make -C firmware/arduino host       -> host/build/driver (g++ build of the plain C++ logic)
#   make -C firmware/arduino harness    -> build-sim/harness (simavr harness, needs libsimavr-dev)
# Debian packages: gcc-avr avr-libc arduino-core-avr arduino-mk (+ simavr libsimavr-dev libelf-dev).

BOARD_TAG    = uno
TARGET       = wmsn_node
ARDUINO_LIBS = SPI
ARDUINO_DIR ?= /usr/share/arduino
ARDMK_DIR   ?= /usr/share/arduino
AVR_TOOLS_DIR ?= /usr
MONITOR_PORT ?= /dev/ttyACM0
LOCAL_CPP_SRCS = $(wildcard src/*.cpp)
# Debian's avr-gcc 5.4 lacks DECIMAL_DIG in <float.h>; WString.cpp needs it.
CXXFLAGS += -DDECIMAL_DIG=__DECIMAL_DIG__
CFLAGS   += -DDECIMAL_DIG=__DECIMAL_DIG__
# Node id fallback when EEPROM byte 0 is not 1..254: make WMSN_NODE_ID=3
ifdef WMSN_NODE_ID
CPPFLAGS += -DWMSN_NODE_ID=$(WMSN_NODE_ID)
endif
# UART baud to the XBee (SPEC.md: 115200 by default): make WMSN_BAUD=9600
ifdef WMSN_BAUD
CPPFLAGS += -DWMSN_BAUD=$(WMSN_BAUD)
endif

HOST_CXX   ?= g++
HOST_SRCS   = $(wildcard src/*.cpp) host/driver.cpp
SIM_CC     ?= cc

include $(ARDMK_DIR)/Arduino.mk

host: host/build/driver
host/build/driver: $(HOST_SRCS) $(wildcard src/*.h)
	@mkdir -p host/build
	$(HOST_CXX) -std=c++11 -O1 -g -Wall -Wextra -Werror -Isrc -o $@ $(HOST_SRCS)

harness: build-sim/harness
build-sim/harness: sim/harness.c
	@mkdir -p build-sim
	$(SIM_CC) -std=gnu99 -O2 -Wall -Wextra $$(pkg-config --cflags simavr) -o $@ $< \
	  $$(pkg-config --libs simavr) -lelf

.PHONY: host harness
