"""Reconstruct many clips with one set of settings: find the clips, skip those already done with the
same inputs and settings, run the rest (in this process, or as Ray tasks on a local or joined
cluster), write each clip's files as it finishes and a summary of all of them.

The driver (this process) owns every file: it loads the inputs, hands the loaded estimates to a
worker and writes what comes back. Workers therefore need the package but no shared filesystem, and
a Ctrl-C can lose only clips that had not finished.
"""
from __future__ import annotations

import csv
import dataclasses
import hashlib
import io
import json
import os
import socket
import sys
import time
import zipfile
from pathlib import Path
from typing import TYPE_CHECKING, TextIO

from .atomic import write_atomic
from .errors import DiffPhyError, InputError

if TYPE_CHECKING:
    from .optimize import Settings

#: bumped when what a clip's run writes changes, so older results are not skipped as current
FORMAT = 1
#: file names that sit beside estimates but are not clips (results, checkpoints, references)
NOT_CLIPS = {"result.npz", "checkpoint.npz", "ground_truth.npz"}
REFERENCE_SUFFIX = ".ground_truth.npz"
MARKER = "batch.json"  # written last: a clip folder without it (or with another fingerprint) is redone
STATUSES = ("done", "failed", "skipped", "interrupted")
#: the summary's columns before the metrics, and after them
HEAD = ("clip", "status", "frames", "wall_s", "prepare_s", "first_evaluation_s", "compile_wait_s", "jax_cache_hits",
        "jax_cache_misses", "jax_compile_s", "worker", "jax_cache", "estimates", "video", "reference")
TAIL = ("warnings", "error")
#: metric keys every row of the summary has, whether or not a clip got that far (a reference adds more)
BASE_METRICS = {"kinematics": ("tv", "mpjpe_2d", "foot_skate_pct", "contact_pct", "penetration_mm",
                               "penetration_max_mm"),
                "physics": ("tv", "mpjpe_2d", "foot_skate_pct", "contact_pct", "penetration_mm",
                            "penetration_max_mm", "continuity_max_mm", "fell")}
INSTALL_HINT = "pip install 'diffphy-studio[cluster]' (in a checkout: pip install -e '.[cluster]')"


@dataclasses.dataclass
class Clip:
    name: str
    estimates: Path
    video: Path | None = None
    reference: Path | None = None


# ---------------------------------------------------------------- finding clips
def _is_other_npz(path: Path) -> bool:
    """A result or checkpoint under another name: its archive holds arrays no estimates file has.
    An unreadable file counts as a clip, so that its run fails with the loader's message."""
    try:
        with zipfile.ZipFile(path) as z:
            names = set(z.namelist())
    except (zipfile.BadZipFile, OSError):
        return False
    return "qpos_frames.npy" in names or "windows_done.npy" in names


def _companions(est: Path, alone: bool) -> tuple[Path | None, Path | None]:
    """The video and reference beside an estimates file: <stem>.mp4 / <stem>.ground_truth.npz, or,
    for the only clip of its folder (the layout `diffphy demo` writes), video.mp4 / ground_truth.npz."""
    stem = est.name[:-4]
    video = est.with_name(stem + ".mp4")
    ref = est.with_name(stem + REFERENCE_SUFFIX)
    if not video.exists() and alone and (est.parent / "video.mp4").exists():
        video = est.parent / "video.mp4"
    if not ref.exists() and alone and (est.parent / "ground_truth.npz").exists():
        ref = est.parent / "ground_truth.npz"
    return (video if video.exists() else None), (ref if ref.exists() else None)


def _clip_name(est: Path, root: Path | None) -> str:
    p = est.parent if est.name == "estimates.npz" else est.with_name(est.name[:-4])
    if root is not None:
        try:
            rel = p.resolve().relative_to(root.resolve())
            if rel.parts:
                return "__".join(rel.parts)
        except ValueError:
            pass
    return p.name or "clip"


def _scan_dir(root: Path, exclude: Path | None) -> list[tuple[Path, Path]]:
    found = []
    for f in sorted(root.rglob("*.npz")):
        if exclude is not None and f.resolve().is_relative_to(exclude):
            continue
        if f.name in NOT_CLIPS or f.name.endswith(REFERENCE_SUFFIX) or f.name.endswith(".tmp.npz") \
                or f.name.startswith(".") or _is_other_npz(f):
            continue
        found.append((f, root))
    return found


def find_clips(source: Path | str, out_dir: Path | str | None = None) -> list[Clip]:
    """Clips in a folder (every estimates .npz under it, recursively), a list file (one path per
    line: an estimates file or a folder; blank lines and # comments ignored; relative to the list's
    folder) or one .npz. Anything under out_dir is left out. Names are unique folder names."""
    src = Path(source)
    exclude = Path(out_dir).resolve() if out_dir is not None else None
    if not src.exists():
        raise InputError(src, "not found.", "pass a folder of estimates .npz files, a list file (one path per "
                         "line) or one estimates .npz.")
    entries: list[tuple[Path, Path | None]] = []
    if src.is_dir():
        entries = _scan_dir(src, exclude)
    elif src.suffix == ".npz":
        entries = [(src, None)]
    else:
        try:
            lines = src.read_text().splitlines()
        except (UnicodeDecodeError, OSError) as e:
            raise InputError(src, f"is neither a folder, an .npz nor a readable list file ({e}).",
                             "pass a folder, an estimates .npz, or a text file with one path per line.") from None
        for _n, line in enumerate(lines, 1):
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            p = Path(line).expanduser()
            p = p if p.is_absolute() else src.parent / p
            # a missing path stays in the list: its run fails naming it, the others go on
            entries += _scan_dir(p, exclude) if p.is_dir() else [(p, None)]
    if not entries:
        raise InputError(src, "holds no estimates .npz files.",
                         "convert estimates with `diffphy import` first, or point at the folder that holds them.")
    per_folder: dict[Path, int] = {}
    for f, _ in entries:
        per_folder[f.parent] = per_folder.get(f.parent, 0) + 1
    clips, seen = [], set()
    for f, root in entries:
        name = _clip_name(f, root)
        base, k = name, 2
        while name in seen:
            name, k = f"{base}~{k}", k + 1
        seen.add(name)
        video, ref = _companions(f, per_folder[f.parent] == 1) if f.exists() else (None, None)
        clips.append(Clip(name, f, video, ref))
    return clips


# ---------------------------------------------------------------- fingerprints
def _sha256(path: Path | None) -> str | None:
    if path is None:
        return None
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def fingerprint(clip: Clip, settings: Settings, n_video_frames: int | None) -> str:
    """What a clip's files depend on: the estimates', reference's and video's bytes (the video's
    vertical lines set the ground), its frame count, the settings and the package version. Cheap:
    no prepare."""
    from . import __version__

    doc = {"format": FORMAT, "version": __version__, "settings": dataclasses.asdict(settings),
           "estimates": _sha256(clip.estimates), "reference": _sha256(clip.reference),
           "video": _sha256(clip.video), "video_frames": n_video_frames}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()


def load_marker(clip_dir: Path) -> dict | None:
    try:
        return json.loads((clip_dir / MARKER).read_text())
    except (OSError, ValueError):
        return None


def is_current(clip_dir: Path, fp: str) -> dict | None:
    """The clip's stored marker when its run finished with this fingerprint and its files are there."""
    m = load_marker(clip_dir)
    if m and m.get("status") == "done" and m.get("fingerprint") == fp \
            and (clip_dir / "result.npz").exists() and (clip_dir / "metrics.json").exists():
        return m
    return None


# ---------------------------------------------------------------- one clip (runs in a worker)
_CONFIGURED = False


def _configure_worker(cache_dir: str | None) -> None:
    """Point this process's persistent JAX cache at the driver's folder before anything compiles,
    so that workers on one machine share their compiled kernels; a worker whose own environment
    names a cache keeps it (a cluster node with its cache elsewhere)."""
    global _CONFIGURED
    if _CONFIGURED:
        return
    if cache_dir and not os.environ.get("DIFFPHY_JAX_CACHE"):
        os.environ["DIFFPHY_JAX_CACHE"] = cache_dir
    from . import jax_setup

    jax_setup.configure()
    _CONFIGURED = True


class _JaxEvents:
    """Persistent-cache hits, misses and seconds spent compiling during one clip (jax.monitoring)."""

    def __init__(self):
        self.hits = self.misses = 0
        self.compile_s = 0.0

    def __enter__(self):
        import jax.monitoring as m

        self._m = m
        m.register_event_listener(self._event)
        m.register_event_duration_secs_listener(self._duration)
        return self

    def _event(self, name, **kw):
        if name == "/jax/compilation_cache/cache_hits":
            self.hits += 1
        elif name == "/jax/compilation_cache/cache_misses":
            self.misses += 1

    def _duration(self, name, secs, **kw):
        if name == "/jax/core/compile/backend_compile_duration":
            self.compile_s += float(secs)

    def __exit__(self, *exc):
        self._m.unregister_event_listener(self._event)
        self._m.unregister_event_duration_listener(self._duration)
        return False


class _CompileTurn:
    """Workers on one machine take turns to fill a cold cache: the first clip of a worker process
    takes a machine-wide lock (a file in the cache folder) from just before its optimisation until
    its first loss evaluation, then leaves a marker for the kernel it compiled; the others wait and
    load that kernel from the cache instead of N workers compiling the same code at once on shared
    cores. Once the marker exists nobody waits (tracing, which the cache does not save, then runs in
    parallel). flock is released by the OS if the holder dies."""

    def __init__(self, cache_dir: str | None, key: str = "", timeout_s: float = 900.0):
        # beside JAX's entries, in a folder of ours: its cache keeps only its own files at the top
        d = Path(cache_dir) / "diffphy-batch" if cache_dir else None
        self.lock = d / "compile.lock" if d else None
        self.marker = d / f"compiled-{key}" if d else None
        self.timeout_s = timeout_s
        self._f = None
        self.wait_s = 0.0

    def acquire(self) -> None:
        try:
            import fcntl
        except ImportError:  # no flock (Windows): every worker compiles for itself
            return
        if self.lock is None or self.marker.exists():
            return
        try:
            self.lock.parent.mkdir(parents=True, exist_ok=True)
            self._f = open(self.lock, "a+")
        except OSError:
            return
        t0 = time.monotonic()
        while True:
            try:
                fcntl.flock(self._f, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except OSError:
                if time.monotonic() - t0 > self.timeout_s:  # a hung holder must not stall the batch
                    break
                time.sleep(0.2)
        self.wait_s = time.monotonic() - t0
        if self.marker.exists():  # the holder we waited for compiled it
            self.release(compiled=False)

    def release(self, compiled: bool = False) -> None:
        if self._f is None:
            return
        if compiled:
            try:
                self.marker.touch()
            except OSError:
                pass
        self._f.close()  # closing drops the flock
        self._f = None


def _kernel_key(settings, fps: float) -> str:
    """What the compiled window kernels depend on, as far as a batch varies: the settings, the
    frame rate (steps per frame), the versions and the backend; not the body or camera, which enter
    the kernels as arguments (optimize.window_kernel)."""
    import jax

    from . import __version__

    doc = [dataclasses.asdict(settings), float(fps), __version__, jax.__version__, jax.default_backend()]
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()[:16]


_TURN_TAKEN = False


def run_clip(job: dict) -> dict:
    """Reconstruct one loaded clip as `diffphy reconstruct` does; returns {"result", "report", "row"}.
    job: name, est, ref, estimates (path, for messages), settings, cache_dir, compile_turn, video (path or None)."""
    global _TURN_TAKEN
    _configure_worker(job.get("cache_dir"))
    from . import blas_threads, jax_setup, metrics, pipeline, plausibility

    blas_threads.limit(1)  # as in a Ray worker (OMP_NUM_THREADS=1); blas_threads says why

    est, ref, settings, label = job["est"], job.get("ref"), job["settings"], job["estimates"]
    t0 = time.time()
    warnings = [str(w) for w in plausibility.check_estimates(est, label)]
    setup = pipeline.prepare(est, placement=settings.placement, video=job.get("video"))
    warnings += [str(w) for w in plausibility.check_ground(setup, est, label)]
    prepare_s = time.time() - t0
    shared = jax_setup.PERSISTENT_CACHE and not os.environ.get("DIFFPHY_NO_JAX_CACHE")
    turn = _CompileTurn(str(jax_setup.cache_dir()) if job.get("compile_turn") and not _TURN_TAKEN and shared
                        else None, _kernel_key(settings, est.fps))
    seen = {"first": None}

    def progress(p):
        if seen["first"] is None:
            seen["first"] = p.elapsed_s
            turn.release(compiled=True)

    with _JaxEvents() as ev:
        turn.acquire()
        _TURN_TAKEN = True
        try:
            res = pipeline.reconstruct(est, settings=settings, progress=progress, setup=setup)
        finally:
            turn.release()
    if res.settings.get("stopped"):
        warnings.append(str(res.settings["stopped"]))
    jump = pipeline.continuity_warning(res)
    if jump:
        warnings.append(jump)
    rep = metrics.report(res, est, ref)
    rep["wall_s"] = time.time() - t0
    row = {"frames": est.n_frames, "wall_s": round(rep["wall_s"], 3), "prepare_s": round(prepare_s, 3),
           "first_evaluation_s": None if seen["first"] is None else round(seen["first"], 3),
           "compile_wait_s": round(turn.wait_s, 3), "jax_cache_hits": ev.hits, "jax_cache_misses": ev.misses,
           "jax_compile_s": round(ev.compile_s, 3), "worker": f"{socket.gethostname()}:{os.getpid()}",
           "jax_cache": str(jax_setup.cache_dir()) if shared else None, "warnings": " | ".join(warnings)}
    return {"result": res, "report": rep, "row": row}


# ---------------------------------------------------------------- the batch (runs in the driver)
def _error_text(e: BaseException) -> str:
    """One line for the summary: a user error's own message, else its type and message (Ray wraps a
    task's exception; its cause is what went wrong)."""
    cause = getattr(e, "cause", None)
    if isinstance(cause, BaseException):
        e = cause
    text = str(e) if isinstance(e, DiffPhyError) else f"{type(e).__name__}: {e}"
    return " ".join(text.split())[:2000]


def flatten(report: dict | None) -> dict:
    out = {}
    for row in ("kinematics", "physics"):
        for k, v in ((report or {}).get(row) or {}).items():
            out[f"{row}.{k}"] = v
    return out


def columns(rows: list[dict]) -> list[str]:
    from .metrics import TABLE_COLUMNS

    order = [k for k, _ in TABLE_COLUMNS]
    metric_cols = []
    for row in ("kinematics", "physics"):
        keys = set(BASE_METRICS[row]) | {c.split(".", 1)[1] for r in rows for c in r if c.startswith(row + ".")}
        keys = sorted(keys, key=lambda k: (order.index(k) if k in order else len(order), k))
        metric_cols += [f"{row}.{k}" for k in keys]
    return list(HEAD) + metric_cols + list(TAIL)


def write_summary(out: Path, rows: list[dict], meta: dict) -> None:
    cols = columns(rows)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({c: ("" if r.get(c) is None else r.get(c)) for c in cols})
    write_atomic(out / "summary.csv", buf.getvalue().encode())
    counts = {s: sum(r["status"] == s for r in rows) for s in STATUSES}
    doc = dict(meta, counts=counts, columns=cols, clips=[{c: r.get(c) for c in cols} for r in rows])
    write_atomic(out / "summary.json", json.dumps(doc, indent=2, default=str).encode())


class ProgressLine:
    """Clip counts and an ETA, one self-overwriting line on a terminal, one line per change else."""

    def __init__(self, total: int, slots: int, stream=None):
        self.total, self.slots = total, max(1, slots)
        self.stream = stream
        self.t0 = time.time()
        self._last = None

    def __call__(self, counts: dict, in_flight: int, final: bool = False) -> None:
        stream = self.stream or sys.stderr
        finished = counts["done"] + counts["failed"]
        left = self.total - finished - counts["skipped"] - counts["interrupted"]
        running = min(in_flight, self.slots)
        el = time.time() - self.t0
        # from finished runs only: a file that fails at once says nothing of how long a run takes
        eta = "?" if not counts["done"] else _fmt_s(el / counts["done"] * left)
        text = (f"clips {finished + counts['skipped']}/{self.total}: {counts['done']} done, {counts['failed']} failed, "
                f"{counts['skipped']} skipped, {running} running, {max(0, left - running)} queued; "
                f"{_fmt_s(el)} elapsed, ETA {eta if left else '0s'}")
        tty = hasattr(stream, "isatty") and stream.isatty()
        state = (tuple(counts.values()), running)
        if tty:
            stream.write("\r" + text.ljust(100) + ("\n" if final else ""))
        elif state != self._last:  # a log file gets a line per change, not one per second
            stream.write(text + "\n")
        self._last = state
        stream.flush()


def _fmt_s(s: float) -> str:
    s = int(round(s))
    return f"{s // 3600}h{s // 60 % 60:02d}m" if s >= 3600 else (f"{s // 60}m{s % 60:02d}s" if s >= 60 else f"{s}s")


def _load(clip: Clip):
    """(estimates, reference, n_video_frames); raises the loaders' InputErrors."""
    from . import estimates as est_mod

    n_video = None
    if clip.video is not None:
        from . import video

        n_video = video.probe(clip.video).n_frames
    est = est_mod.load(clip.estimates, n_video_frames=n_video)
    ref = est_mod.load(clip.reference) if clip.reference is not None else None
    return est, ref, n_video


class _Backend:
    """In-process execution: one clip at a time, run when its result is asked for."""

    slots = 1
    ahead = 0
    description = "in-process (1 worker)"

    def __init__(self):
        self._jobs: dict[int, dict] = {}

    def submit(self, job):
        key = len(self._jobs)
        self._jobs[key] = job
        return key

    def wait(self, pending):
        return [next(iter(pending))]

    def fetch(self, key):
        return run_clip(self._jobs.pop(key))

    def cancel(self, pending):
        pass

    def close(self):
        pass


class _RayBackend:
    """Clips as Ray tasks, one per clip; GPU clusters get one GPU per task."""

    ahead = 1  # one clip loaded and queued beyond the free slots, so none idles between clips

    def __init__(self, workers: int | None, address: str | None):
        try:
            import ray
        except ImportError:
            flag = "--address" if address else "--workers"
            raise InputError("<command line>", f"{flag} needs Ray, which is not installed.",
                             f"{INSTALL_HINT}, or run with --workers 1 (in this process).", flag) from None
        import logging

        self.ray = ray
        self.started = address is None
        pkg_root = str(Path(__file__).resolve().parents[1])
        from . import jax_setup

        env = {"DIFFPHY_JAX_CACHE": str(jax_setup.cache_dir())}
        if self.started:
            # local workers import this checkout and share its cache folder whatever the environment
            env["PYTHONPATH"] = os.pathsep.join(p for p in (pkg_root, os.environ.get("PYTHONPATH")) if p)
            if os.environ.get("DIFFPHY_NO_JAX_CACHE"):
                env["DIFFPHY_NO_JAX_CACHE"] = os.environ["DIFFPHY_NO_JAX_CACHE"]
            ray.init(num_cpus=int(workers), include_dashboard=False, logging_level=logging.WARNING,
                     log_to_driver=False, runtime_env={"env_vars": env})
        else:
            # joined nodes keep their own environment (their own cache folder if they name one); the
            # driver's cache path is passed per task as the fallback
            try:
                ray.init(address=address, logging_level=logging.WARNING, log_to_driver=False)
            except (ConnectionError, RuntimeError, ValueError) as e:
                raise InputError("<command line>", f"could not join a Ray cluster at {address} "
                                 f"({' '.join(str(e).split())[:300]}).",
                                 "start one with `ray start --head` (then `ray start --address=HEAD:6379` on the "
                                 "other machines) and pass the head's address, or 'auto' on a cluster machine.",
                                 "--address") from None
        res = ray.cluster_resources()
        self.gpus = int(res.get("GPU", 0))
        cpus = int(res.get("CPU", 1))
        slots = self.gpus if self.gpus else cpus
        if workers and not self.started:
            slots = min(slots, int(workers))
        self.slots = max(1, slots)
        if self.gpus:
            # a fresh process per clip (Ray's default for GPU tasks): JAX binds its device at start,
            # and the next clip may get another GPU; the shared persistent cache makes it cheap
            self.task = ray.remote(num_gpus=1, num_cpus=1, max_retries=1)(run_clip)
        else:
            self.task = ray.remote(num_cpus=1, max_retries=1)(run_clip)
        where = "local Ray" if self.started else f"Ray cluster at {address}"
        self.description = (f"{where}: {cpus} CPUs, {self.gpus} GPUs; {self.slots} clips at a time"
                            + (" (1 GPU each)" if self.gpus else ""))

    def submit(self, job):
        return self.task.remote(job)

    def wait(self, pending):
        ready, _ = self.ray.wait(list(pending), num_returns=1, timeout=1.0)
        return ready

    def fetch(self, ref):
        return self.ray.get(ref)

    def cancel(self, pending):
        for ref in pending:
            try:
                self.ray.cancel(ref, force=True)
            except Exception:  # noqa: BLE001 - already finished or gone
                pass

    def close(self):
        # a local Ray stops with its workers; a joined cluster stays up, only this driver leaves
        self.ray.shutdown()


def run_batch(source: Path | str, out_dir: Path | str, settings: Settings, workers: int | None = None,
              address: str | None = None, stream: TextIO | None = None, compile_turn: bool = True) -> list[dict]:
    """Reconstruct every clip of source into out_dir/<clip>/ (result.npz, metrics.json, batch.json)
    and write out_dir/summary.csv + summary.json; returns the summary's rows. A KeyboardInterrupt
    cancels the running clips, writes the summary of what finished and is raised again.
    compile_turn: Ray workers on one machine fill a cold compile cache one at a time (_CompileTurn)."""
    from . import __version__, jax_setup

    out = Path(out_dir)
    clips = find_clips(source, out)
    out.mkdir(parents=True, exist_ok=True)
    stream = stream or sys.stderr
    rows: dict[str, dict] = {}
    todo = []
    for c in clips:
        base = {"clip": c.name, "estimates": str(c.estimates), "video": c.video and str(c.video),
                "reference": c.reference and str(c.reference)}
        try:
            n_video = None
            if c.video is not None and c.estimates.exists():
                from . import video

                n_video = video.probe(c.video).n_frames
            fp = fingerprint(c, settings, n_video) if c.estimates.exists() else None
        except (OSError, DiffPhyError) as e:
            fp = None
            rows[c.name] = dict(base, status="failed", error=_error_text(e))
            continue
        m = is_current(out / c.name, fp) if fp else None
        if m:
            # the paths as found now: the folder may have moved since the run
            rows[c.name] = {**m.get("row", {}), **flatten(m.get("report")), **base, "status": "skipped"}
        else:
            todo.append((c, fp, base))
    # nothing to run (a rerun of a finished batch): no cluster to start or join
    use_ray = bool(todo) and (address is not None or (workers or 1) > 1)
    backend = _RayBackend(workers, address) if use_ray else _Backend()
    meta = {"source": str(source), "out": str(out), "version": __version__, "settings": dataclasses.asdict(settings),
            "runner": backend.description, "jax_cache": str(jax_setup.cache_dir())}
    skipped = sum(r["status"] == "skipped" for r in rows.values())
    stream.write(f"{len(clips)} clips ({skipped} already done with these inputs and settings, "
                 f"{len(rows) - skipped} unreadable); {backend.description}\n")
    counts = {s: sum(r["status"] == s for r in rows.values()) for s in STATUSES}
    bar = ProgressLine(len(clips), backend.slots, stream)
    pending: dict = {}
    queue = list(todo)
    last_summary = 0.0

    def ordered():
        return [rows[c.name] for c in clips if c.name in rows]

    def record(clip, fp, base, outcome=None, error=None):
        d = out / clip.name
        if error is None:
            d.mkdir(parents=True, exist_ok=True)
            outcome["result"].save(d / "result.npz")
            write_atomic(d / "metrics.json", json.dumps(outcome["report"], indent=2).encode())
            row = dict(base, **outcome["row"])
            marker = {"status": "done", "fingerprint": fp, "row": row, "report": outcome["report"]}
            row = dict(row, **flatten(outcome["report"]), status="done")
        else:
            row = dict(base, status="failed", error=error)
            marker = {"status": "failed", "fingerprint": fp, "row": row}
            d.mkdir(parents=True, exist_ok=True)
        write_atomic(d / MARKER, json.dumps(marker, indent=2, default=str).encode())
        rows[clip.name] = row
        counts[row["status"]] += 1

    try:
        bar(counts, 0)
        while queue or pending:
            # a few clips beyond the free slots: the loaded estimates of a big dataset stay out of memory
            while queue and len(pending) < backend.slots + backend.ahead:
                c, fp, base = queue.pop(0)
                try:
                    est, ref, _ = _load(c)
                except (OSError, DiffPhyError) as e:
                    record(c, fp, base, error=_error_text(e))
                    bar(counts, len(pending))
                    continue
                job = {"name": c.name, "est": est, "ref": ref, "estimates": str(c.estimates), "settings": settings,
                       "video": c.video and str(c.video),
                       "cache_dir": str(jax_setup.cache_dir()), "compile_turn": use_ray and compile_turn}
                pending[backend.submit(job)] = (c, fp, base)
            bar(counts, len(pending))
            for ref in backend.wait(pending) if pending else ():
                c, fp, base = pending[ref]
                try:
                    outcome = backend.fetch(ref)
                except Exception as e:  # noqa: BLE001 - this clip failed; the others go on
                    del pending[ref]
                    record(c, fp, base, error=_error_text(e))
                else:
                    del pending[ref]  # only now: a Ctrl-C while it ran must mark it interrupted
                    try:
                        record(c, fp, base, outcome)
                    except DiffPhyError as e:  # e.g. a NaN result refused by save, a full disk
                        record(c, fp, base, error=_error_text(e))
            bar(counts, len(pending))
            if time.time() - last_summary > 10:
                write_summary(out, ordered(), meta)
                last_summary = time.time()
    except KeyboardInterrupt:
        backend.cancel(pending)
        for c, _fp, base in list(pending.values()) + queue:
            rows[c.name] = dict(base, status="interrupted")
            counts["interrupted"] += 1
        bar(counts, 0, final=True)
        write_summary(out, ordered(), meta)
        stream.write(f"interrupted: {len(pending)} submitted and {len(queue)} waiting clips not finished; "
                     f"finished ones are in {out} (a rerun skips them)\n")
        raise
    finally:
        backend.close()  # also on an unexpected error: a local Ray must not outlive the batch
    bar(counts, 0, final=True)
    result = ordered()
    write_summary(out, result, meta)
    return result
