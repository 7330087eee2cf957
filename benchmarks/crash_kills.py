"""Crash safety: SIGKILL `pipeline run` at random moments of a tiny real pipeline and check the
cache after every kill.

    python benchmarks/crash_kills.py [--kills 30] [--seed 0] [--promotion-kills 6]
                                     [--resume-every 1] [--keep]

Builds a throwaway project in a temporary folder: a tiny stages file with the real kinds
(scene -> train -> depth, grasp -> execute -> report; see STAGES) and a snapshot of the
project's code (pipeline/ and kernels/, so that edits made to the working tree while the
benchmark runs change nothing). Then:

1. one uninterrupted warm-up run (compiles kernels, fills the convex-hull cache) and one
   uninterrupted reference run, timed stage by stage; the reference keeps each stage's output
   digest (the "output" field of its manifest) and files;
2. `--kills` rounds: a fresh outputs folder (the engine makes it), `python -m pipeline run
   --rerun off` (every third round `--rerun save`) in its own session, killed with SIGKILL
   (the whole process group) after a random time: the N kill times are stratified fractions
   of a whole run's wall time (one uniform draw in each of N equal slices, shuffled), so each
   is uniform over the run and together they cover it evenly. A whole run's time is the
   reference's, then that of the latest run that ran every stage (the machine is shared and
   its speed drifts); a run that ends before its kill is repeated (at most twice) with the
   kill at the same fraction of that run's time;
3. `--promotion-kills` more rounds aimed at promotion: the stage (taken in turn) has its tmp
   folder watched with inotify, and the run is killed 0-2 ms after, in turn, the manifest's
   temporary file is created, the manifest is renamed into place, or the folder is renamed into
   objects/ (so the kill lands while the manifest is written, around the folder's rename, or
   while the cache link, the pointer and the state are swapped in);
4. after every kill, the integrity of the outputs folder: every cache/<key> symlink resolves to
   an objects/ folder whose manifest reads, names <key>, lists files that all exist with the
   listed size and digest (each re-hashed with pipeline.engine.hashing.file_digest), combine to its
   "output", and no file it does not list; every pointer of the pipeline folder names a
   complete entry of its own stage; a stage state that says ok names a complete entry;
5. then (every round, or every `--resume-every` rounds) the run again to completion: it must
   exit 0, run none of the stages that were complete before the kill, leave nothing in tmp/,
   pass the integrity check, produce the reference's output digest for every stage (a file
   that states wall-clock figures, report.md's stage times and training speed or a
   metrics.json's seconds, may differ from the reference's in those alone: such a file is
   compared with them masked, and the stage counted apart), and `pipeline status` must call
   every stage fresh.

Where each kill landed is read from the run's progress lines ("[i/n] NAME ..." / "... done
in") and from what it left in the outputs folder (a tmp/ folder with or without its
manifest, an object without its cache link, a cache entry without its pointer, ...).

Prints a line per kill and a summary; exits 1 if any check failed.
"""

from __future__ import annotations

import argparse
import collections
import ctypes
import json
import os
import random
import re
import select
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from pipeline.engine.cache import MANIFEST, OBJECT_NAME, KEY_NAME, POINTER_TARGET, TMP_NAME, instance_file  # noqa: E402
from pipeline.engine.hashing import combine, file_digest  # noqa: E402

PIPELINE = "crash"

STAGES = """
[pipeline]
name = "crash"
device = "cpu"
seed = 0

[stages.scene]
kind = "scene"
objects = [{ shape = "tumbler" }, { shape = "bottle" }]
layout = "singulated"
spp = 1
test_spp = 1
max_bounces = 6
light_samples = 1
light_grid = 2
[stages.scene.cameras]
width = 64
height = 48
elevations = [30.0, 60.0]
per_ring = [4, 2]
test_every = 3

[stages.train]
kind = "train"
inputs = ["scene"]
iterations = 60
target_samples = 2048
levels = 4
log2_table = 12
max_resolution = 128
hidden = 16
occupancy_cell = 0.02
occupancy_warmup = 32
test_views = 1
checkpoints = [30]

[stages.depth]
kind = "depth"
inputs = ["train", "scene"]
methods = ["vanilla", "threshold"]
[stages.depth.camera]    # the PhoXi S scaled from 516 x 386 to 64 x 48
width = 64
height = 48
fx = 68.5
fy = 68.5
cx = 32.0
cy = 24.0

[stages.grasp]
kind = "grasp"
inputs = ["scene"]
policy = "rank"
candidates = 200

[stages.execute]
kind = "execute"
inputs = ["scene", "grasp"]
top = 1

[stages.report]
kind = "report"
inputs = ["scene", "train", "depth", "grasp", "execute"]
"""

STARTED = re.compile(r"^\[(\d+)/(\d+)\] (\S+) \.\.\.")
FINISHED = re.compile(r"^\[(\d+)/(\d+)\] (\S+) (done|FAILED) in ([0-9.]+) s")
RUN_TIMEOUT = 600.0

# -- inotify (Linux), through ctypes ----------------------------------------------------------

IN_MOVED_TO, IN_CREATE, IN_DELETE_SELF, IN_MOVE_SELF = 0x80, 0x100, 0x400, 0x800


class Inotify:
    def __init__(self) -> None:
        self._libc = ctypes.CDLL(None, use_errno=True)
        self.fd = self._libc.inotify_init1(os.O_NONBLOCK | os.O_CLOEXEC)
        if self.fd < 0:
            raise OSError(ctypes.get_errno(), "inotify_init1")

    def watch(self, path: Path, mask: int) -> None:
        if self._libc.inotify_add_watch(self.fd, os.fsencode(path), ctypes.c_uint32(mask)) < 0:
            raise OSError(ctypes.get_errno(), f"inotify_add_watch {path}")

    def events(self, timeout: float) -> list[tuple[int, str]]:
        if not select.select([self.fd], [], [], timeout)[0]:
            return []
        try:
            buf = os.read(self.fd, 1 << 16)
        except BlockingIOError:
            return []
        out, i = [], 0
        while i + 16 <= len(buf):
            _wd, mask, _cookie, n = struct.unpack_from("iIII", buf, i)
            out.append((mask, buf[i + 16:i + 16 + n].rstrip(b"\0").decode(errors="replace")))
            i += 16 + n
        return out

    def close(self) -> None:
        os.close(self.fd)


# -- running the pipeline ----------------------------------------------------------------------

class Run:
    """One `python -m pipeline run` in its own session, its output stamped line by line."""

    def __init__(self, proj: Path, env: dict[str, str], rerun: str, log: Path):
        self.log = log
        self.lines: list[tuple[float, str]] = []
        self.started = time.monotonic()
        self.proc = subprocess.Popen([sys.executable, "-m", "pipeline", "run", "stages.toml", "--rerun", rerun],
                                     cwd=proj, env=env, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, start_new_session=True)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        self.killed_at: float | None = None
        self.exited_before_kill = False
        self.ended: float | None = None

    def _read(self) -> None:
        with open(self.log, "wb") as f:
            for raw in self.proc.stdout:  # type: ignore[union-attr]
                f.write(raw)
                f.flush()
                self.lines.append((time.monotonic() - self.started, raw.decode(errors="replace").rstrip("\n")))

    def kill(self) -> None:
        """SIGKILL the whole process group (unless the run already ended), and wait until it is gone."""
        now = time.monotonic() - self.started
        if self.proc.poll() is not None:
            self.exited_before_kill = True
        else:
            try:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.killed_at = now
            except ProcessLookupError:
                self.exited_before_kill = True
        self.proc.wait()
        self.ended = time.monotonic()
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            try:
                os.killpg(self.proc.pid, 0)
            except (ProcessLookupError, PermissionError):
                break
            time.sleep(0.01)
        self._reader.join(timeout=30)

    def finish(self, timeout: float = RUN_TIMEOUT) -> int:
        try:
            rc = self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            rc = self.proc.wait()
        self.ended = time.monotonic()
        self._reader.join(timeout=30)
        return rc

    @property
    def wall(self) -> float:
        """Seconds from the start to the process's exit."""
        return (self.ended or time.monotonic()) - self.started

    def text(self) -> list[str]:
        return [line for _, line in self.lines]

    def started_stages(self) -> list[str]:
        return [m.group(3) for line in self.text() if (m := STARTED.match(line))]

    def finished_stages(self) -> list[str]:
        return [m.group(3) for line in self.text() if (m := FINISHED.match(line)) and m.group(4) == "done"]


TRIGGERS = ("manifest created", "manifest in place", "folder renamed")
"""The moments of a promotion an aimed kill follows, taken in turn: the manifest's temporary file
created in the stage's tmp folder (the kill lands while it is written and fsynced), the manifest
renamed into place (lands before or during the folder's rename into objects/), the folder renamed
away (lands during the cache link, the pointer or the state)."""


def aim_at_promotion(run: Run, outputs: Path, stage: str, trigger: str, rng: random.Random) -> str:
    """Kill `run` 0-2 ms after `trigger` (one of TRIGGERS) happens to `stage`'s tmp folder, or as
    soon as a later moment is seen. Returns what was seen."""
    prefix = f"{stage}-"
    folder = None
    while folder is None:
        if run.proc.poll() is not None:
            return "run ended first"
        try:
            folder = next((Path(e.path) for e in os.scandir(outputs / "tmp")
                           if e.name.startswith(prefix) and TMP_NAME.fullmatch(e.name) and e.is_dir()), None)
        except FileNotFoundError:
            pass
        if folder is None:
            time.sleep(0.005)
    temp = re.compile(r"\." + re.escape(MANIFEST) + r"\.[0-9a-f]+\.tmp")
    rank = TRIGGERS.index(trigger)

    def seen_in(names) -> int:  # the latest moment these names show (-1: none)
        return 1 if MANIFEST in names else 0 if any(temp.fullmatch(n) for n in names) else -1

    try:
        ino = Inotify()
        ino.watch(folder, IN_CREATE | IN_MOVED_TO | IN_MOVE_SELF | IN_DELETE_SELF)
    except OSError:
        ino = None
    try:
        seen = -1
        while seen < rank:
            try:
                seen = max(seen, seen_in(os.listdir(folder)))
            except FileNotFoundError:
                seen = 2
            if seen >= rank:
                break
            if ino is None:  # busy-poll
                if run.proc.poll() is not None:
                    return "run ended first"
                continue
            for mask, name in ino.events(0.2):
                seen = max(seen, 2 if mask & (IN_MOVE_SELF | IN_DELETE_SELF) else seen_in([name]))
            if seen < rank and run.proc.poll() is not None:
                return "run ended first"
        end = time.perf_counter() + rng.uniform(0.0, 0.002)
        while time.perf_counter() < end:
            pass
        run.kill()
        return TRIGGERS[seen] + ("" if seen == rank else f", {trigger} missed")
    finally:
        if ino is not None:
            ino.close()


# -- integrity of the outputs folder -------------------------------------------------------------

def _all_files(folder: Path) -> set[str]:
    """Every non-folder below `folder` (symbolic links to folders included), relative posix."""
    out = set()
    for dirpath, dirnames, filenames in os.walk(folder):
        rel = Path(dirpath).relative_to(folder)
        out.update((rel / n).as_posix() for n in filenames)
        out.update((rel / n).as_posix() for n in dirnames if os.path.islink(os.path.join(dirpath, n)))
    return out


def check_outputs(outputs: Path) -> dict:
    """Problems (must be none), complete entries by key, the pointers found, and what a crash may
    leave without harm (unreferenced objects, temporary links and files of an atomic write)."""
    problems: list[str] = []
    debris: list[str] = []
    complete: dict[str, dict] = {}
    referenced: set[str] = set()
    cache, objects = outputs / "cache", outputs / "objects"
    for link in sorted(cache.iterdir()) if cache.is_dir() else []:
        name = f"cache/{link.name}"
        if not KEY_NAME.fullmatch(link.name):
            (debris if link.name.startswith(".") and link.name.endswith(".lnk") else problems).append(
                name if link.name.startswith(".") else f"{name}: not a cache key")
            continue
        if not link.is_symlink():
            problems.append(f"{name}: not a symbolic link")
            continue
        target = os.readlink(link)
        m = re.fullmatch(r"\.\./objects/(.+)", target)
        if not m or not OBJECT_NAME.fullmatch(m.group(1)):
            problems.append(f"{name} -> {target}: not an objects/ folder")
            continue
        folder = objects / m.group(1)
        referenced.add(folder.name)
        if not folder.is_dir():
            problems.append(f"{name} -> {target}: dangling")
            continue
        try:
            man = json.loads((folder / MANIFEST).read_text())
        except (OSError, ValueError) as e:
            problems.append(f"{name}: manifest unreadable ({type(e).__name__}: {e})")
            continue
        bad = []
        if man.get("key") != link.name:
            bad.append(f"manifest key {man.get('key')!r} is not the entry's")
        if not folder.name.startswith(link.name[:16]):
            bad.append(f"object {folder.name} is not named after the key")
        files = man.get("files")
        if not isinstance(files, dict):
            bad.append("manifest has no files table")
            files = {}
        digests = {}
        for rel, entry in sorted(files.items()):
            try:
                size, _mtime, digest = entry
            except (TypeError, ValueError):
                bad.append(f"{rel}: manifest entry {entry!r} is not [size, mtime_ns, digest]")
                continue
            digests[rel] = digest
            p = folder / rel
            if not p.is_file():
                bad.append(f"{rel}: listed but missing")
                continue
            if p.stat().st_size != size:
                bad.append(f"{rel}: size {p.stat().st_size}, manifest says {size}")
            elif file_digest(p) != digest:
                bad.append(f"{rel}: digest differs from the manifest's")
        unlisted = sorted(_all_files(folder) - set(files) - {MANIFEST})
        if unlisted:
            bad.append("files not in the manifest: " + ", ".join(unlisted[:5]) + (" ..." if len(unlisted) > 5 else ""))
        if man.get("output") != combine(digests):
            bad.append("manifest's output is not the combination of its files' digests")
        if bad:
            problems += [f"{name} ({man.get('stage')}): {b}" for b in bad]
        else:
            complete[link.name] = man
    orphans = []
    for obj in sorted(objects.iterdir()) if objects.is_dir() else []:
        if not OBJECT_NAME.fullmatch(obj.name):
            problems.append(f"objects/{obj.name}: not an object name")
        elif obj.name not in referenced:
            orphans.append(obj.name)
    pointers: dict[str, str] = {}
    pdir = outputs / PIPELINE
    for p in sorted(pdir.iterdir()) if pdir.is_dir() else []:
        if p.name in (".state", ".stages-file"):
            continue
        if p.name.startswith(".") and (p.name.endswith(".lnk") or p.name.endswith(".tmp")):
            debris.append(f"{PIPELINE}/{p.name}")
            continue
        if not p.is_symlink():
            problems.append(f"{PIPELINE}/{p.name}: not a pointer")
            continue
        m = POINTER_TARGET.fullmatch(os.readlink(p))
        if not m:
            problems.append(f"{PIPELINE}/{p.name} -> {os.readlink(p)}: not a cache entry")
        elif m.group(1) not in complete:
            problems.append(f"{PIPELINE}/{p.name} -> cache/{m.group(1)}: not a complete entry")
        elif instance_file(str(complete[m.group(1)].get("stage"))) != p.name:
            problems.append(f"{PIPELINE}/{p.name} -> an entry of stage {complete[m.group(1)].get('stage')!r}")
        else:
            pointers[p.name] = m.group(1)
    sdir = pdir / ".state"
    for s in sorted(sdir.iterdir()) if sdir.is_dir() else []:
        if s.name.startswith("."):
            debris.append(f"{PIPELINE}/.state/{s.name}")
            continue
        try:
            state = json.loads(s.read_text())
        except (OSError, ValueError) as e:
            problems.append(f"{PIPELINE}/.state/{s.name}: unreadable ({type(e).__name__})")
            continue
        if state.get("status") == "ok" and state.get("key") not in complete:
            problems.append(f"{PIPELINE}/.state/{s.name}: ok, but names no complete entry")
    for p in outputs.iterdir() if outputs.is_dir() else []:
        if p.name.startswith(".") and p.name.endswith(".tmp"):
            debris.append(p.name)
    tmp = sorted(p.name for p in (outputs / "tmp").iterdir()) if (outputs / "tmp").is_dir() else []
    return {"problems": problems, "complete": complete, "pointers": pointers, "orphans": orphans,
            "debris": debris, "tmp": tmp}


def landing(run: Run, outputs: Path, state: dict, stages: list[str]) -> tuple[str, str]:
    """(where the kill landed: startup / a stage / promotion / between stages / wrap-up / after exit,
    a detail)."""
    if run.exited_before_kill:
        return "after exit", f"the run had ended ({run.wall:.1f} s)"
    started, finished = run.started_stages(), run.finished_stages()
    if not started:
        return "startup", "before the first stage started"
    stage = started[-1]
    if stage in finished:
        if set(finished) >= set(stages) or stage == stages[-1]:
            return "wrap-up", "after the last stage"
        return "between stages", f"after {stage} finished"
    mine = [outputs / "tmp" / n for n in state["tmp"] if n.startswith(f"{stage}-")]
    if mine:
        names = set(os.listdir(mine[0])) if mine[0].is_dir() else set()
        if MANIFEST in names:
            return "promotion", f"{stage}: manifest written, not yet renamed into objects/"
        if any(n.startswith(f".{MANIFEST}.") for n in names):
            return "promotion", f"{stage}: writing the manifest"
        return stage, "running (or hashing its files)"
    objs = [o for o in state["orphans"] if _manifest_stage(outputs / "objects" / o) == stage]
    if objs:
        return "promotion", f"{stage}: renamed into objects/, no cache link yet"
    entry = next((k for k, m in state["complete"].items() if m.get("stage") == stage), None)
    if entry is None:
        return stage, "starting (no tmp folder yet)"
    if state["pointers"].get(instance_file(stage)) != entry:
        return "promotion", f"{stage}: cache link made, pointer not yet"
    st = _read_json(outputs / PIPELINE / ".state" / f"{instance_file(stage)}.json")
    if not st or st.get("key") != entry:
        return "promotion", f"{stage}: pointer set, state not yet written"
    return "promotion", f"{stage}: state written, before its 'done' line"


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _manifest_stage(folder: Path) -> str | None:
    return (_read_json(folder / MANIFEST) or {}).get("stage")


# -- comparing a stage's output with the reference's ----------------------------------------------

TIMING_KEY = re.compile(r"seconds|per_second|timings?$")
NUMBER = re.compile(r"\d+(\.\d+)?")


def _strip_timings(x):
    if isinstance(x, dict):
        return {k: _strip_timings(v) for k, v in x.items() if not TIMING_KEY.search(k)}
    if isinstance(x, list):
        return [_strip_timings(v) for v in x]
    return x


def _mask_report(text: str) -> list[str]:
    out, timed = [], False
    for line in text.splitlines():
        if line.startswith("## "):
            timed = line.startswith("## Stage times")
        if timed or re.match(r"\| (training time|samples per second) \|", line) or line.startswith("In all:"):
            line = NUMBER.sub("#", line)
        out.append(line)
    return out


def same_but_timings(a: Path, b: Path) -> bool:
    """Whether two files differ only in wall-clock figures (a metrics.json's seconds, report.md's
    stage times and training speed)."""
    try:
        if a.suffix == ".json":
            return _strip_timings(json.loads(a.read_text())) == _strip_timings(json.loads(b.read_text()))
        if a.name == "report.md":
            return _mask_report(a.read_text()) == _mask_report(b.read_text())
    except (OSError, ValueError):
        return False
    return False


def stage_outputs(outputs: Path, stages: list[str]) -> dict[str, tuple[Path, dict] | None]:
    out = {}
    for s in stages:
        folder = outputs / PIPELINE / instance_file(s)
        man = _read_json(folder / MANIFEST)
        out[s] = (folder.resolve(), man) if man else None
    return out


def compare(ref: dict, new: dict) -> tuple[list[str], list[str], list[str]]:
    """(stages equal to the reference, stages differing in timing fields only, mismatches)."""
    exact, timing, bad = [], [], []
    for s, r in ref.items():
        n = new.get(s)
        if n is None:
            bad.append(f"{s}: no artifact")
            continue
        (rdir, rman), (ndir, nman) = r, n
        if rman["output"] == nman["output"]:
            exact.append(s)
            continue
        rf, nf = ({k: v[2] for k, v in m["files"].items()} for m in (rman, nman))
        if set(rf) != set(nf):
            bad.append(f"{s}: files differ: {sorted(set(rf) ^ set(nf))[:5]}")
            continue
        diff = [k for k in rf if rf[k] != nf[k]]
        wrong = [k for k in diff if not same_but_timings(rdir / k, ndir / k)]
        if wrong:
            bad.append(f"{s}: {', '.join(wrong[:5])} differ from the reference")
        else:
            timing.append(s)
    return exact, timing, bad


def status_check(proj: Path, env: dict[str, str], stages: list[str]) -> list[str]:
    r = subprocess.run([sys.executable, "-m", "pipeline", "status", "stages.toml"], cwd=proj, env=env,
                       capture_output=True, text=True, timeout=300)
    if r.returncode != 0:
        return [f"pipeline status exited {r.returncode}: {r.stderr.strip()[-300:]}"]
    labels = {}
    for line in r.stdout.splitlines():
        parts = line.split()
        if len(parts) >= 2 and parts[1] in stages and line.startswith("  "):
            labels[parts[1]] = parts[0]
    return [f"status: {s} is {labels.get(s, 'missing')}" for s in stages if labels.get(s) != "fresh"]


# -- the benchmark ---------------------------------------------------------------------------------

def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--kills", type=int, default=30, help="random kills (default 30)")
    ap.add_argument("--promotion-kills", type=int, default=6,
                    help="extra kills aimed at a stage's promotion, stages taken in turn (default 6)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the kill times (default 0)")
    ap.add_argument("--resume-every", type=int, default=1,
                    help="run to completion after every n-th kill (default 1: after each); the others are wiped")
    ap.add_argument("--keep", action="store_true", help="keep the temporary project folder")
    args = ap.parse_args()
    rng = random.Random(args.seed)
    t_start = time.monotonic()

    proj = Path(tempfile.mkdtemp(prefix="crash_kills-"))
    src = proj / "src"
    for pkg in ("pipeline", "kernels"):
        shutil.copytree(REPO / pkg, src / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    (proj / "stages.toml").write_text(STAGES.lstrip())
    (proj / "logs").mkdir()
    env = dict(os.environ, PYTHONPATH=str(src), PYTHONDONTWRITEBYTECODE="1", PYTHONUNBUFFERED="1")
    env.pop("PIPELINE_RERUN_RECORDING_ID", None)
    outputs = proj / "outputs"
    commit = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    dirty = subprocess.run(["git", "-C", str(REPO), "status", "--porcelain", "pipeline", "kernels"],
                           capture_output=True, text=True).stdout.strip()
    print(f"project {proj} (code of {commit}{', with uncommitted changes' if dirty else ''}, copied)", flush=True)

    failures: list[str] = []

    def uninterrupted(label: str) -> Run:
        run = Run(proj, env, "off", proj / "logs" / f"{label}.log")
        rc = run.finish()
        if rc != 0:
            print("\n".join(run.text()[-30:]))
            raise SystemExit(f"the {label} run failed (exit {rc}); see above")
        return run

    warm = uninterrupted("warmup")
    shutil.move(str(outputs), str(proj / "warmup-outputs"))
    warm_out = stage_outputs(proj / "warmup-outputs", warm.finished_stages())
    ref_run = uninterrupted("reference")
    stages = ref_run.finished_stages()
    shutil.move(str(outputs), str(proj / "reference"))
    ref = stage_outputs(proj / "reference", stages)
    state = check_outputs(proj / "reference")
    if state["problems"]:
        failures += [f"reference: {p}" for p in state["problems"]]
    T = ref_run.wall
    starts = {m.group(3): t for t, line in ref_run.lines if (m := STARTED.match(line))}
    ends = {m.group(3): (t, float(m.group(5))) for t, line in ref_run.lines if (m := FINISHED.match(line))}
    print(f"warm-up run: {warm.wall:.1f} s; reference run: {T:.1f} s "
          f"(first stage starts at {min(starts.values()):.1f} s)")
    for s in stages:
        print(f"  {s:<8} {starts[s]:5.1f} - {ends[s][0]:5.1f} s  ({ends[s][1]:.1f} s)  output {ref[s][1]['output']}")
    exact, timing, bad = compare(ref, warm_out)
    print(f"  against the warm-up run: {len(exact)} equal, {len(timing)} differing in timing fields only "
          f"({', '.join(timing) or '-'}), {len(bad)} mismatched")
    failures += [f"warm-up vs reference: {b}" for b in bad]

    plan = [("random", (i + rng.random()) / args.kills) for i in range(args.kills)]  # fractions of a run
    rng.shuffle(plan)
    plan += [("aimed", (stages[i % len(stages)], TRIGGERS[i % len(TRIGGERS)])) for i in range(args.promotion_kills)]

    by_landing: collections.Counter = collections.Counter()
    aimed_landing: collections.Counter = collections.Counter()
    promotion_details: collections.Counter = collections.Counter()
    counts = collections.Counter()
    T_run = T  # how long a whole run takes now: the reference's, then the latest whole run's
    for k, (how, what) in enumerate(plan, 1):
        rerun = "save" if k % 3 == 0 else "off"
        if outputs.exists():
            shutil.rmtree(outputs)
        run = Run(proj, env, rerun, proj / "logs" / f"kill-{k:02d}.log")
        if how == "random":
            for attempt in range(3):
                t = what * T_run
                try:
                    run.proc.wait(timeout=max(0.0, t - (time.monotonic() - run.started)))
                except subprocess.TimeoutExpired:
                    pass
                run.kill()
                if not run.exited_before_kill or attempt == 2:
                    break
                # Faster than a whole run was: the kill is repeated at the same fraction of this run's time.
                counts["retimed"] += 1
                problems = check_outputs(outputs)["problems"]
                failures.extend(f"kill {k}, a run that ended before its kill: after the resumed run: {p}"
                                for p in problems)
                counts["integrity"] += bool(problems)
                counts["checks"] += 1
                print(f"    (kill {k}: the run ended in {run.wall:.1f} s, before {t:.2f} s; repeated at "
                      f"{what:.2f} of {run.wall:.1f} s)", flush=True)
                T_run = run.wall
                shutil.rmtree(outputs)
                run = Run(proj, env, rerun, proj / "logs" / f"kill-{k:02d}-{attempt + 2}.log")
            aim = f"at {what:.2f} x {T_run:4.1f} = {t:5.2f} s"
        else:
            stage, trigger = what
            seen = aim_at_promotion(run, outputs, stage, trigger, rng)
            if run.killed_at is None and not run.exited_before_kill:
                run.kill()
            aim = f"{stage} promotion ({seen})"
        state = check_outputs(outputs)
        where, detail = landing(run, outputs, state, stages)
        (by_landing if how == "random" else aimed_landing)[where] += 1
        if where == "promotion":
            promotion_details[detail.split(": ", 1)[1]] += 1
        when = f"{run.killed_at:6.2f} s" if run.killed_at is not None else "   -   "
        problems = [f"after the kill: {p}" for p in state["problems"]]
        counts["debris"] += len(state["debris"])
        counts["orphans"] += len(state["orphans"])
        note = []
        if state["orphans"]:
            note.append(f"{len(state['orphans'])} unreferenced object(s)")
        if state["debris"]:
            note.append("left " + ", ".join(state["debris"]))
        resumed = ""
        if k % args.resume_every == 0 or k == len(plan):
            done_before = {m.get("stage") for m in state["complete"].values()}
            again = Run(proj, env, rerun, proj / "logs" / f"resume-{k:02d}.log")
            rc = again.finish()
            ran = again.started_stages()
            if rc == 0 and ran == stages:
                T_run = again.wall  # a whole run: the next kill times scale to it
            after = check_outputs(outputs)
            if rc != 0:
                problems.append(f"the run after the kill exited {rc}: " + " | ".join(again.text()[-5:]))
            problems += [f"after the resumed run: {p}" for p in after["problems"]]
            if after["tmp"]:
                problems.append(f"tmp/ not empty after the completed run: {after['tmp']}")
            rerun_cached = sorted(done_before & set(ran))
            if rerun_cached:
                problems.append(f"the resumed run re-ran stage(s) already cached: {rerun_cached}")
            exact, timing, bad = compare(ref, stage_outputs(outputs, stages))
            counts["exact"] += len(exact)
            counts["timing"] += len(timing)
            counts["mismatch"] += len(bad)
            problems += [f"output: {b}" for b in bad]
            problems += status_check(proj, env, stages)
            if rerun == "save" and ran and not (outputs / f"{PIPELINE}.rrd").is_file():
                problems.append("--rerun save: no recording after the completed run")
            kept = sorted(set(state["debris"]) & set(after["debris"]))
            counts["debris kept"] += len(kept)
            resumed = (f"; resumed in {again.wall:4.1f} s, ran {','.join(ran) or 'nothing'}, "
                       f"outputs {len(exact)} equal + {len(timing)} timing-only"
                       + (f", {len(kept)} temporary file(s) still there" if kept else ""))
            counts["resumed"] += 1
        counts["checks"] += 1 + bool(resumed)
        counts["integrity"] += any(p.startswith("after the kill") for p in problems)
        counts["integrity"] += any(p.startswith("after the resumed") for p in problems)
        failures += [f"kill {k}: {p}" for p in problems]
        label = f"{where} ({detail})"
        print(f"kill {k:2d}/{len(plan)} {how:<6} {aim:<42} landed {when} in {label:<62} "
              f"{len(state['complete'])} entries: {'ok' if not problems else 'FAILED'}"
              + (f" [{'; '.join(note)}]" if note else "") + resumed, flush=True)
        for p in problems:
            print(f"    {p}")

    total = time.monotonic() - t_start
    order = ["startup"] + stages + ["promotion", "between stages", "wrap-up", "after exit"]
    fmt = lambda c: ", ".join(f"{n} {c[n]}" for n in order if c[n])  # noqa: E731
    print()
    print(f"random kills by where they landed ({args.kills}): {fmt(by_landing)}"
          + (f" ({counts['retimed']} repeated: the run had ended first)" if counts["retimed"] else ""))
    if args.promotion_kills:
        print(f"kills aimed at promotion ({args.promotion_kills}): {fmt(aimed_landing)}")
    if promotion_details:
        print("promotion kills by step: " + ", ".join(f"{d} {n}" for d, n in promotion_details.most_common()))
    print(f"integrity failures: {counts['integrity']} of {counts['checks']} checks (every cache entry, pointer"
          f" and state, after each kill and after each completed run)")
    print(f"mismatched outputs: {counts['mismatch']} of {counts['resumed'] * len(stages)} stage outputs "
          f"after {counts['resumed']} completed runs ({counts['exact']} equal to the reference's digest, "
          f"{counts['timing']} differing in wall-clock fields only)")
    other = [f for f in failures if ": after the kill: " not in f and ": after the resumed run: " not in f
             and ": output: " not in f]
    print(f"other failed checks (exit status, tmp/ left, cached stages re-run, status, warm-up): {len(other)}")
    print(f"left by kills, harmless: {counts['orphans']} unreferenced object(s) (`pipeline clean` removes them), "
          f"{counts['debris']} temporary file(s)/link(s) of an interrupted atomic write "
          f"({counts['debris kept']} still there after the completed run)")
    print(f"total time: {total:.0f} s ({total / 60:.1f} min)")
    if args.keep:
        print(f"kept {proj}")
    else:
        shutil.rmtree(proj, ignore_errors=True)
    if failures:
        print(f"FAILED: {len(failures)} check(s)")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
