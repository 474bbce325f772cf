"""The imperative shell: serial port, captures, the results store."""
