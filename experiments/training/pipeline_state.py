"""A pipeline's run, moved: ``python -m experiments.pipeline --out DIR --pack FILE`` writes what the run under
``DIR`` cannot re-make in minutes into one tar; ``--unpack FILE`` puts it back, on another machine or on the same
one after its disk was lost, and the run's own command goes on from there.

Packed: every finished step's stamp (with its outputs' hashes), the start marker and checkpoint of each step in
flight, the weights files under ``ckpt/`` that a step still to run reads (or re-makes a dataset from), and every
output outside ``data/`` and ``ckpt/`` (weights, calibration, evaluation, model card: kilobytes to megabytes).
Not packed: the datasets (gigabytes of PNG; their steps are deterministic and take minutes), which the next run
re-makes where a step still to run reads them and checks against the hash each stamp recorded; the finished
trainings' weights nothing still to run reads (their hashes stay in the stamps); the logs.

The datasets name their folder (``data.yaml``), so a run is unpacked into the folder it was packed from: in
another, every re-made dataset would hash otherwise and every training after it would run again.
"""
from __future__ import annotations

import io
import json
import logging
import os
import tarfile
import time
from pathlib import Path

from experiments.training import pipeline_parallel
from experiments.training.pipeline import ROOT, STAMPS, Hasher, _resolve, _stamp, _started, read_stamp, step_lock

log = logging.getLogger("pipeline")

MANIFEST = "pack.json"  # inside the tar: where the run was, when, at which commit, what the tar holds
RE_MADE = ("@data/",)   # outputs a run re-makes rather than carries


def _refuse_running(steps, out: Path) -> None:
    for step in steps:
        if (out / STAMPS / f"{step.name}.lock").is_file():
            try:
                with step_lock(out, step):
                    pass
            except RuntimeError as e:
                raise SystemExit(f"--pack: {e} (its steps resume from their checkpoints)") from None


def finished_stamps(steps, out: Path) -> dict[str, dict]:
    """{step: its stamp, with every output's hash}, for each step that finished (a stamp, no start marker, and
    each output here or recorded); an older stamp gets its outputs' hashes here."""
    hasher, done = Hasher(), {}
    for step in steps:
        stamp = read_stamp(out, step)
        if stamp is None or _started(out, step).is_file():
            continue
        outputs = dict(stamp.get("outputs") or {})
        for o in step.outputs:
            if o not in outputs and _resolve(o, out).exists():
                outputs[o] = hasher.of(_resolve(o, out))
        if set(outputs) >= set(step.outputs):
            done[step.name] = {**stamp, "outputs": outputs}
    return done


def carried_files(steps, out: Path, done: dict[str, dict]) -> list[Path]:
    """The files a run under ``out`` goes on from (see the module's docstring), relative to ``out``."""
    deps = pipeline_parallel.dependencies(steps)
    by_name = {s.name: s for s in steps}
    need = {s.name for s in steps if s.name not in done}  # to run, or re-made for a step to run
    for step in reversed(steps):
        if step.name in need:
            need |= {d for d in deps[step.name] if d in done and _re_made(by_name[d])}
    read = {d for n in need for d in deps[n]}
    files: list[Path] = []
    for step in steps:
        if step.name in done:
            files.append(_stamp(out, step))
            keep = [o for o in step.outputs if not o.startswith(RE_MADE) and
                    (step.name in read or not o.startswith("@ckpt/"))]
            files += [f for o in keep for f in _files(_resolve(o, out))]
        elif _started(out, step).is_file():
            files.append(_started(out, step))
            if step.resume_from and _resolve(step.resume_from, out).is_file():
                files.append(_resolve(step.resume_from, out))
    return [f.relative_to(out) for f in files]


def _re_made(step) -> bool:
    return any(o.startswith(RE_MADE) for o in step.outputs)


def _files(path: Path) -> list[Path]:
    return sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path] if path.is_file() else []


def _commit() -> str:
    """The checkout's commit, read from .git (no process: a pack is also made by tests that start none)."""
    try:
        head = (ROOT / ".git" / "HEAD").read_text().strip()
        if not head.startswith("ref: "):
            return head
        ref = head[5:]
        if (ROOT / ".git" / ref).is_file():
            return (ROOT / ".git" / ref).read_text().strip()
        packed = (ROOT / ".git" / "packed-refs").read_text().splitlines()
        return next(line.split()[0] for line in packed if line.endswith(" " + ref))
    except (OSError, StopIteration):
        return "unknown"  # not a git checkout (an installed copy, a worktree)


def pack(graph_, out: Path, file: Path) -> dict:
    """Write the run under ``out`` into ``file`` (whole or not at all); returns the manifest."""
    steps = graph_.steps
    if not (out / STAMPS).is_dir():
        raise SystemExit(f"--pack: {out} holds no pipeline run (no {STAMPS}/)")
    _refuse_running(steps, out)
    done = finished_stamps(steps, out)
    files = carried_files(steps, out, done)
    manifest = {"out": str(out), "packed": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "commit": _commit(),
                "finished": [s.name for s in steps if s.name in done],
                "in_flight": [s.name for s in steps if _started(out, s).is_file()],
                "files": [str(f) for f in files], "bytes": sum((out / f).stat().st_size for f in files)}
    file.parent.mkdir(parents=True, exist_ok=True)
    tmp = file.with_name(file.name + ".tmp")
    with tarfile.open(tmp, "w") as tar:
        _add_bytes(tar, MANIFEST, json.dumps(manifest, indent=1).encode())
        names = {str(_stamp(out, s).relative_to(out)): s.name for s in steps}
        for f in files:
            if str(f) in names:  # the stamp as finished_stamps completed it
                _add_bytes(tar, str(f), (json.dumps(done[names[str(f)]]) + "\n").encode())
            else:
                tar.add(out / f, arcname=str(f), recursive=False)
    os.replace(tmp, file)
    log.info("packed %d finished steps, %d in flight, %d files (%.1f MB) into %s", len(manifest["finished"]),
             len(manifest["in_flight"]), len(files), manifest["bytes"] / 1e6, file)
    return manifest


def _add_bytes(tar: tarfile.TarFile, name: str, data: bytes) -> None:
    info = tarfile.TarInfo(name)
    info.size, info.mtime = len(data), int(time.time())
    tar.addfile(info, io.BytesIO(data))


def unpack(file: Path, out: Path) -> dict:
    """Put a packed run back under ``out``, the folder it was packed from, which must hold no run; returns the
    manifest."""
    try:
        with tarfile.open(file) as tar:
            manifest = json.load(tar.extractfile(MANIFEST))
            if Path(manifest["out"]) != out:
                raise SystemExit(f"--unpack: {file} holds the run of {manifest['out']}, not {out}: unpack it there "
                                 "(its datasets name that folder; re-made elsewhere they would hash otherwise and "
                                 "every training would run again)")
            held = sorted(p.name for p in (out / STAMPS).glob("*") if p.suffix in (".json", ".started"))
            if held:
                raise SystemExit(f"--unpack: {out} already holds a run ({len(held)} stamps, e.g. {held[0]}): "
                                 "remove it or unpack elsewhere")
            tar.extractall(out, members=[m for m in tar.getmembers() if m.name != MANIFEST], filter="data")
    except (OSError, tarfile.TarError, KeyError, json.JSONDecodeError, TypeError) as e:
        raise SystemExit(f"--unpack: {file} is not a packed pipeline run ({type(e).__name__}: {e})") from None
    log.info("unpacked %d finished steps, %d in flight (packed %s at commit %s) into %s; go on with the run's "
             "command", len(manifest["finished"]), len(manifest["in_flight"]), manifest["packed"],
             manifest["commit"][:10], out)
    return manifest
