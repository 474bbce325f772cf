"""REST latency under load, the WebSocket pose delay it costs, and `/robots` against history size.

Everything runs against the real gateway: `python -m gateway run` as its own process, on the
emulator (`gateway emulate --scenario paper-room1` behind a pty, cameras calibrated from its
boards as `demo` does), with a real SQLite file filled beforehand with history rows of an
earlier run (written straight into the file with the store's schema and ids).

1. History size: the same gateway started on a file with SMALL rows of history and then on one
   with LARGE rows; `/robots`, `/robots/{sig}` and `/robots/{sig}/poses` (a default page) timed
   by one client; the large/small ratio of each median (1.0 means independent of history).
2. Load, on the large file: REST p50/p99 at 1, 10 and 50 closed-loop clients (each sends its
   next request when the last answer is in; keep-alive connections) for each endpoint, from a
   separate load process (so the measuring WebSocket client shares no interpreter with it).
3. WebSocket pose delay = receive time (UTC, here) - the pose's `t_wall`, per pose, at idle
   and while 50 clients poll `/robots/{sig}/poses`, in the same run: the p50 ratio load/idle.
   `t_wall` is the key-frame instant, so this includes the fusion latency (`latency_s`, about
   1-3 s); the part after the pose was made, receive - (t_wall + latency_s), is printed too,
   since it is the part HTTP load can delay.
4. The gateway's RSS (from /proc) before the load, at its end, and a few seconds after.

    python bench/bench_api.py --quick      # 10k and 1M rows, 4 s per level: about 3 minutes
    python bench/bench_api.py              # 10 s per level

The machine is shared: numbers are for comparison within one run, not absolute.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing as mp
import shutil
import socket
import sqlite3
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import websockets.sync.client

from gateway.commands.demo import calibrate
from gateway.emulator.process import EmulatorProcess
from gateway.io.store import Store

SMALL, LARGE = 10_000, 1_000_000
CLIENTS = (1, 10, 50)
ENDPOINTS = ("/robots", "/robots/{sig}", "/robots/{sig}/poses")
LARGEST_PAGE = "/robots/{sig}/poses?since_wall=0&limit=1000"  # 1000 poses of the history


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def fill_history(path: Path, rows: int, robots: int = 4) -> None:
    """`rows` poses of an earlier run, 0.5 s apart and ending now, in a new store file."""
    Store(path).close()  # the schema, and run 1
    conn = sqlite3.connect(path)
    conn.execute("PRAGMA journal_mode = OFF")  # a scratch file: no journal while filling
    conn.execute("PRAGMA synchronous = OFF")
    conn.execute("PRAGMA cache_size = -200000")  # 200 MB: the indexes stay in memory
    with conn:
        now = time.time()
        start = now - rows * 0.5 / robots
        cur = conn.execute(
            "INSERT INTO runs (started_utc, started_wall, version) VALUES ('history', ?, 'bench')",
            (start,),
        )
        run = int(cur.lastrowid or 0)
        body = {
            "type": "pose",
            "position": [1.8, 2.2, 0.3],
            "views": [1, 2, 4],
            "method": "robust",
            "reproj_rms_px": 0.8,
            "tracked": [1.79, 2.21, 0.3],
            "velocity": [0.21, -0.05, 0.0],
            "accepted": True,
            "latency_s": 2.3,
            "revision": 0,
            "covariance": [[4e-6, 1e-7, 0.0], [1e-7, 5e-6, 2e-7], [0.0, 2e-7, 9e-6]],
            "run": run,
        }

        # the JSON of a pose with robot, t, index and t_wall appended (json.dumps per row
        # would be most of the fill time)
        template = json.dumps(body)[:-1] + ', "robot": %d, "t": %r, "index": %d, "t_wall": %r}'

        def gen() -> Any:
            for i in range(rows):
                robot, t = 1 + i % robots, (i // robots) * 0.5
                wall = round(start + t, 6)
                text = template % (robot, t, i // robots, wall)
                yield (run, robot, t, wall, text)

        conn.executemany(
            "INSERT INTO poses (run, robot, t, t_wall, body) VALUES (?, ?, ?, ?, ?)", gen()
        )
    conn.execute("PRAGMA journal_mode = WAL")  # as the store keeps it
    conn.close()


class GatewayProcess:
    """`python -m gateway run` on the emulator's pty, on database `db`."""

    def __init__(self, emu_path: str, cameras: Path, db: Path, log: Path) -> None:
        self.port = free_port()
        self.base = f"http://127.0.0.1:{self.port}/api/v1"
        cmd = [sys.executable, "-m", "gateway", "run", "--serial", emu_path]
        cmd += ["--cameras", str(cameras), "--db", str(db), "--port", str(self.port)]
        self.log = log.open("a")
        self.proc = subprocess.Popen(cmd, stdout=self.log, stderr=self.log)
        self.robot = self._wait_for_a_robot()

    def _wait_for_a_robot(self) -> int:
        end = time.monotonic() + 120
        while time.monotonic() < end:
            if self.proc.poll() is not None:
                raise RuntimeError(f"the gateway exited {self.proc.returncode}")
            try:
                robots = httpx.get(self.base + "/robots", timeout=2).json()
                if robots:
                    return int(robots[0]["robot"])
            except (httpx.TransportError, ValueError):
                pass
            time.sleep(0.5)
        raise RuntimeError("no pose from the gateway within 120 s")

    def rss_mb(self) -> float:
        for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
        return float("nan")

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(10)
        self.log.close()


# --- the load process --------------------------------------------------------------------
def _load_main(url: str, clients: int, seconds: float, out: Any) -> None:
    """Closed-loop clients on `url` for `seconds`; sends (latencies_s, errors) to `out`.

    Each client is one keep-alive HTTP/1.1 connection written and read by hand with asyncio
    streams: a general client (httpx) costs the load process about a millisecond of CPU per
    request, enough on a shared 2-core machine to make the clients, not the gateway, the
    bottleneck. Every connection is open (and has had one answer) before the clock starts."""
    parts = httpx.URL(url)
    request = (
        f"GET {parts.raw_path.decode()} HTTP/1.1\r\nHost: {parts.host}:{parts.port}\r\n\r\n"
    ).encode()

    async def get(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> int:
        writer.write(request)
        head = await reader.readuntil(b"\r\n\r\n")
        status = int(head.split(b" ", 2)[1])
        length = 0
        for line in head.split(b"\r\n"):
            name, _, value = line.partition(b":")
            if name.strip().lower() == b"content-length":
                length = int(value)
        await reader.readexactly(length)
        return status

    connected: list[int] = []

    async def client(lat: list[float], errors: list[int], ready: asyncio.Event) -> None:
        reader, writer = await asyncio.open_connection(parts.host, parts.port)
        await get(reader, writer)
        connected.append(1)
        await ready.wait()
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            t = time.perf_counter()
            status = await get(reader, writer)
            lat.append(time.perf_counter() - t)
            if status != 200:
                errors.append(status)
        writer.close()

    async def main() -> tuple[list[float], list[int]]:
        lat: list[float] = []
        errors: list[int] = []
        ready = asyncio.Event()
        tasks = [asyncio.create_task(client(lat, errors, ready)) for _ in range(clients)]
        while len(connected) < clients:
            await asyncio.sleep(0.05)
        ready.set()
        await asyncio.gather(*tasks)
        return lat, errors

    out.send(asyncio.run(main()))
    out.close()


def start_load(url: str, clients: int, seconds: float) -> tuple[Any, Any]:
    ctx = mp.get_context("spawn")
    mine, theirs = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_load_main, args=(url, clients, seconds, theirs))
    proc.start()
    return proc, mine


# --- the WebSocket listener ----------------------------------------------------------------
class PoseDelays:
    """Pose delays seen on the WebSocket: receive - t_wall, and receive - (t_wall + latency)."""

    def __init__(self, base: str) -> None:
        self.url = base.replace("http", "ws") + "/ws"
        self.samples: list[tuple[float, float, float]] = []  # received (UTC), delay, after
        self._stop = False
        self._connected = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        if not self._connected.wait(30):
            raise RuntimeError(f"no WebSocket at {self.url}")

    def _run(self) -> None:
        with websockets.sync.client.connect(self.url) as ws:
            self._connected.set()
            while not self._stop:
                try:
                    text = ws.recv(timeout=0.5)
                except TimeoutError:
                    continue
                now = time.time()
                ev = json.loads(text)
                if ev.get("type") == "pose" and ev.get("t_wall") is not None:
                    delay = now - ev["t_wall"]
                    self.samples.append((now, delay, delay - (ev.get("latency_s") or 0.0)))

    def window(self, t0: float, t1: float) -> list[tuple[float, float]]:
        return [(d, a) for (t, d, a) in self.samples if t0 <= t <= t1]

    def close(self) -> None:
        self._stop = True
        self._thread.join(5)


def pct(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    s = sorted(values)
    return s[min(len(s) - 1, round(q * (len(s) - 1)))]


def time_pair(urls: tuple[str, str], n: int) -> tuple[float, float]:
    """Median seconds of GETs of each url, `n` rounds of one each (which goes first alternates,
    so both see the same machine load), after 3 warm-up rounds."""
    times: tuple[list[float], list[float]] = ([], [])
    with httpx.Client(timeout=30) as c:
        for i in range(n + 3):
            for k in (0, 1) if i % 2 else (1, 0):
                t = time.perf_counter()
                c.get(urls[k]).raise_for_status()
                if i >= 3:
                    times[k].append(time.perf_counter() - t)
    return statistics.median(times[0]), statistics.median(times[1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="4 s per load level")
    ap.add_argument("--seconds", type=float, default=None, help="seconds per load level")
    ap.add_argument("--small", type=int, default=SMALL, help="history rows, small file")
    ap.add_argument("--large", type=int, default=LARGE, help="history rows, large file")
    ap.add_argument("--keep", action="store_true", help="keep the work folder (databases, logs)")
    args = ap.parse_args()
    seconds = args.seconds or (4.0 if args.quick else 10.0)
    work = Path(tempfile.mkdtemp(prefix="bench-api-"))
    obs, cameras = work / "OBS.json", work / "CAMERAS.json"
    print(f"bench_api: work in {work}; {seconds:g} s per load level", flush=True)
    emu = EmulatorProcess("paper-room1", 1, 2, 115200, "fine", calibration_obs=obs)
    second = EmulatorProcess("paper-room1", 2, 2, 115200, "fine")
    try:
        calibrate(obs, cameras)
        # 1. history size: two gateways at once, one per file, asked in alternation
        dbs = {rows: work / f"history-{rows}.sqlite3" for rows in (args.small, args.large)}
        for rows, db in dbs.items():
            t = time.perf_counter()
            fill_history(db, rows)
            print(f"filled {rows} rows in {time.perf_counter() - t:.1f} s", flush=True)
        small = GatewayProcess(second.path, cameras, dbs[args.small], work / "gateway-small.log")
        try:
            gw = GatewayProcess(emu.path, cameras, dbs[args.large], work / "gateway.log")
            n = 100 if args.quick else 300
            print(f"\n1. one client, median ms of {n}: {args.small} vs {args.large} history rows")
            for ep in ENDPOINTS:
                urls = (small.base + ep.format(sig=small.robot), gw.base + ep.format(sig=gw.robot))
                a, b = time_pair(urls, n)
                print(f"   {ep:22s} {a * 1e3:7.2f} {b * 1e3:7.2f}   ratio {b / a:.2f}", flush=True)
        finally:
            small.stop()
            second.close()

        # 2-4. load, on the large file
        ws = PoseDelays(gw.base)
        try:
            rss0 = gw.rss_mb()
            quiet = max(2 * seconds, 12.0)  # idle windows and the 50-client levels
            t0 = time.time()
            time.sleep(quiet)
            idle = ws.window(t0, time.time())
            print(f"\n2. REST under closed-loop clients (ms; requests; errors), robot {gw.robot}")
            loaded: dict[str, list[tuple[float, float]]] = {}
            rss_peak = rss0
            for ep in (*ENDPOINTS, LARGEST_PAGE):
                url = gw.base + ep.format(sig=gw.robot)
                for n in CLIENTS:
                    t1 = time.time()
                    proc, pipe = start_load(url, n, quiet if n == 50 else seconds)
                    while not pipe.poll(0.5):
                        rss_peak = max(rss_peak, gw.rss_mb())
                    lat, errors = pipe.recv()
                    proc.join()
                    if "poses" in ep and n == 50:
                        loaded[ep] = ws.window(t1 + 1.0, time.time())  # all connected by then
                    print(
                        f"   {ep:48s} {n:3d} clients  p50 {pct(lat, 0.5) * 1e3:8.2f}  "
                        f"p99 {pct(lat, 0.99) * 1e3:8.2f}  {len(lat):6d}  {len(errors)}",
                        flush=True,
                    )
            t2 = time.time()
            time.sleep(quiet)
            idle += ws.window(t2, time.time())
            rss_after = gw.rss_mb()
            print(
                "\n3. WebSocket pose delay (s): receive - t_wall | receive - (t_wall + latency_s)"
            )
            windows = {"idle (before and after)": idle}
            windows |= {f"50 clients on {ep}": w for ep, w in loaded.items()}
            for name, win in windows.items():
                d, e = [x[0] for x in win], [x[1] for x in win]
                print(
                    f"   {name:60s} n={len(win):3d}  p50 {pct(d, 0.5):.3f}  p99 {pct(d, 0.99):.3f}"
                    f"  |  p50 {pct(e, 0.5) * 1e3:.1f} ms  p99 {pct(e, 0.99) * 1e3:.1f} ms"
                )
            di, ai = pct([x[0] for x in idle], 0.5), pct([x[1] for x in idle], 0.5)
            for ep, win in loaded.items():
                dl, al = pct([x[0] for x in win], 0.5), pct([x[1] for x in win], 0.5)
                print(
                    f"   ratio load/idle p50, {ep}: delay {dl / di:.2f}, after the pose {al / ai:.2f}"
                )
            print(
                f"\n4. gateway RSS: {rss0:.0f} MB before, {rss_peak:.0f} MB peak under load, "
                f"{rss_after:.0f} MB {quiet:g} s after"
            )
        finally:
            ws.close()
            gw.stop()
    finally:
        emu.close()
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)  # the 1M-row file is about 0.5 GB


if __name__ == "__main__":
    main()
