"""`diffphy bench studio`: does the studio stream the improving motion at >= 10 updates per second
while a reconstruction runs, without slowing the run by more than 10%?

One process: a real studio (viser server + its main loop) on the built-in demo clip, playback on.
`--client chromium` (default) connects Debian's headless Chromium through Playwright; `--client
none` leaves nobody connected, which isolates the studio's own loop. The rate is counted where the
frames leave the studio: the frames the view sent with the physics body on them, per second, from
the first improvement to the end of the run; the latency is how long each improvement waited before
a frame showed it. (viser's client opens its websocket in a web worker and its messages are
zstd-compressed, so counting inside the page would mean re-implementing its protocol.)
Reconstructions of the same clip and settings alternate: headless (no client, playback off) and
started through the studio's Reconstruct path; the slowdown is the ratio of their median wall
times. On a machine without a GPU, Chromium draws WebGL in software on the same cores as the run;
its CPU time is recorded. The first, untimed run compiles.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

CHROMIUM = Path("/usr/bin/chromium")
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-background-networking",
         "--disable-component-update", "--disable-sync"]
def _browser_cpu_s() -> float:
    """CPU seconds (user + system) used so far by every chromium process on this machine."""
    tick = os.sysconf("SC_CLK_TCK")
    total = 0.0
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            if "chromium" not in (d / "comm").read_text():
                continue
            fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
            total += (int(fields[11]) + int(fields[12])) / tick
        except (OSError, IndexError, ValueError):
            continue
    return total


def _wait(cond, timeout_s: float, what: str) -> None:
    t0 = time.time()
    while not cond():
        if time.time() - t0 > timeout_s:
            raise TimeoutError(f"timed out after {timeout_s:.0f} s waiting for {what}")
        time.sleep(0.02)


class _ShownCounter:
    """Wraps Studio._on_best and View.show_frame: when each improvement arrived, and when the view
    first drew a frame of it."""

    def __init__(self, st):
        self.arrived: list[float] = []
        self.shown: list[float] = []
        self.frames = 0
        self.sent: list[float] = []  # when show_frame sent a frame with the physics body
        self._pending = False
        on_best, show = st._on_best, st.view.show_frame

        def counted_best(qpos):
            on_best(qpos)
            self.arrived.append(time.time())
            self._pending = True

        def counted_show(tr, ui, img):
            show(tr, ui, img)
            self.frames += 1
            if tr.phys_qpos is not None:
                self.sent.append(time.time())
            if self._pending:
                self._pending = False
                self.shown.append(time.time())

        st._on_best, st.view.show_frame = counted_best, counted_show
        st.worker._on_best = counted_best

    def latencies_s(self, since: float) -> list[float]:
        arr = [a for a in self.arrived if a >= since]
        out = []
        for a in arr:
            later = [s for s in self.shown if s >= a]
            if later:
                out.append(later[0] - a)
        return out


def run_stream_bench(seconds: float = 1.0, iterations: int = 8, basin_steps: int = 1, rounds: int = 2,
                     port: int = 8476, client: str = "chromium", log=print) -> dict:
    from diffphy_core import synth
    from diffphy_core.bench.accuracy import machine_string

    from . import main
    from .state import RunStatus
    from .worker import ReconstructWorker

    if client == "chromium" and not CHROMIUM.exists():
        raise RuntimeError(f"{CHROMIUM} not found: apt-get install -y chromium (and pip install playwright)")
    tmp = Path(tempfile.mkdtemp(prefix="diffphy-stream-"))
    demo = synth.demo.make_demo(tmp / "demo", seed=0, seconds=seconds)
    p = argparse.ArgumentParser()
    main.add_arguments(p)
    args = p.parse_args(["--video", str(demo["video"]), "--estimates", str(demo["estimates"]),
                         "--project", str(tmp / "project"), "--port", str(port)])
    server, st, url = main.start(args, verbose=False)
    settings = {"iterations": iterations, "basin_steps": basin_steps}
    st.session.set_settings(**settings)
    stop = threading.Event()
    loop = threading.Thread(target=main.loop, args=(st, stop), daemon=True)
    loop.start()
    counter = _ShownCounter(st)

    def headless() -> float:
        status = RunStatus()
        w = ReconstructWorker(status, threading.RLock(), lambda q: None, lambda r, e: None)
        w.start(st.run_request())
        w.join()
        if status.error:
            raise RuntimeError(status.error)
        return status.elapsed_s

    class Connected:
        """The chosen client, connected for one streaming run."""

        def __enter__(self):
            if client == "chromium":
                self.page = browser.new_page(viewport={"width": 1280, "height": 800})
                self.page.goto(url)
                self.page.get_by_text("Video frame").first.wait_for(timeout=60_000)
                _wait(lambda: len(server.get_clients()) > 0, 30, "the browser to connect")
                time.sleep(1.0)  # the initial scene has arrived
            return self

        def times(self) -> np.ndarray:
            return np.asarray(counter.sent, float)

        def __exit__(self, *exc):
            if client == "chromium":
                self.page.close()
                _wait(lambda: len(server.get_clients()) == 0, 30, "the browser to disconnect")

    out = {"benchmark": "studio_stream", "machine": machine_string(), "seconds": seconds, "client": client,
           "settings": settings, "rounds": []}
    pw = browser = None
    try:
        t = time.perf_counter()
        headless()  # compiles (and fills the objective cache both paths use)
        out["compile_run_s"] = time.perf_counter() - t
        log(f"first run (compiles): {out['compile_run_s']:.1f} s")
        if client == "chromium":
            from playwright.sync_api import sync_playwright

            pw = sync_playwright().start()
            browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=FLAGS)
        for r in range(rounds):
            st.ui.playing = False
            b0 = _browser_cpu_s()
            h = headless()
            browser_idle = _browser_cpu_s() - b0
            with Connected() as conn:
                st.ui.playing = True  # the user presses Play: the best motion so far loops at the clip's fps
                frames0 = counter.frames
                b0 = _browser_cpu_s()
                t_press = time.time()
                st._start_run(_NoClientEvent())  # what the Reconstruct button calls
                _wait(lambda: st.worker.running, 30, "the run to start")
                st.worker.join()
                t_end = time.time()
                browser_cpu = _browser_cpu_s() - b0
                _wait(lambda: not st.panels.run.disabled, 30, "the run to finish in the studio")
                st.ui.playing = False
                times = conn.times()
            run = st.ui.run
            win = times[(times >= t_press) & (times <= t_end)]
            # the rate while the improving motion is on screen: from the first physics pose on
            span = (t_end - win[0]) if win.size else float("nan")
            lat = counter.latencies_s(t_press)
            rec = {"headless_s": h, "studio_s": run.elapsed_s, "slowdown": run.elapsed_s / h - 1.0,
                   "phys_updates": int(win.size), "stream_s": span,
                   "updates_per_s": win.size / span if win.size > 1 else 0.0,
                   "frames_drawn": counter.frames - frames0, "improvements": run.updates,
                   "latency_median_ms": 1e3 * statistics.median(lat) if lat else None,
                   "latency_max_ms": 1e3 * max(lat) if lat else None,
                   "browser_cpu_s": browser_cpu, "browser_cpu_s_headless": browser_idle}
            out["rounds"].append(rec)
            log(f"round {r + 1}: headless {h:.1f} s, studio {run.elapsed_s:.1f} s ({100 * rec['slowdown']:+.1f}%); "
                f"{rec['updates_per_s']:.1f} physics frames/s sent ({client} client) over {span:.1f} s; "
                f"{run.updates} improvements, shown after median {rec['latency_median_ms'] or float('nan'):.0f} ms"
                + (f"; the browser used {browser_cpu:.0f} CPU s during the run" if client == "chromium" else ""))
    finally:
        if browser is not None:
            browser.close()
            pw.stop()
        st.worker.cancel()
        st.worker.join(60)
        stop.set()
        loop.join(5)
        server.stop()
    R = out["rounds"]
    out["updates_per_s"] = statistics.median(r["updates_per_s"] for r in R)
    out["slowdown"] = statistics.median(r["studio_s"] for r in R) / statistics.median(r["headless_s"] for r in R) - 1.0
    out["targets"] = {"updates_per_s>=10": bool(out["updates_per_s"] >= 10.0), "slowdown<=10%": bool(out["slowdown"] <= 0.10)}
    log(f"studio stream ({client} client): {out['updates_per_s']:.1f} updates/s (target >= 10), run slowed by "
        f"{100 * out['slowdown']:+.1f}% (target <= 10%) on {out['machine']}")
    return out


class _NoClientEvent:
    """Stands in for a button event with no client (notifications then go to every client)."""

    client = None


def register(bsub) -> None:
    p = bsub.add_parser("studio", help="the studio's live stream: updates/s in a real browser, slowdown of the run")
    p.add_argument("--seconds", type=float, default=1.0, help="length of the demo clip (s)")
    p.add_argument("--iterations", type=int, default=8, help="BFGS iterations per basin of each run")
    p.add_argument("--basin-steps", type=int, default=1)
    p.add_argument("--rounds", type=int, default=2, help="headless/studio pairs (medians are reported)")
    p.add_argument("--port", type=int, default=8476)
    p.add_argument("--client", choices=("chromium", "none"), default="chromium",
                   help="chromium: a real browser draws the stream (in software where there is no GPU); "
                        "none: nobody connected (the studio's own loop)")
    p.add_argument("--json", type=Path)
    p.set_defaults(func=run)


def run(args) -> int:
    out = run_stream_bench(args.seconds, args.iterations, args.basin_steps, args.rounds, args.port, args.client,
                           log=lambda s: print(s, flush=True))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))
        print(f"wrote {args.json}", file=sys.stderr)
    return 0
