"""A pipeline run packed and unpacked (experiments.training.pipeline_state), and the plan of what a run re-makes
(pipeline.plan_remakes), on stamps and outputs made by hand: no step runs here. A real run packed, its folder
lost and the run gone on from the tar is tests/live/test_pipeline.py's last test."""
from __future__ import annotations

import fcntl
import json
import shutil
import tarfile

import pytest

from experiments.training import pipeline, pipeline_state
from experiments.training.pipeline import Hasher, _resolve

STEPS = pipeline.graph(pipeline.FULL).steps
BY_NAME = {s.name: s for s in STEPS}
FAR_CHAIN = ["far_train", "far_val", "far_hard", "far_hard_low", "far_base", "far_hn", "far_hn2"]


def _finish(out, names):
    """Each step as a finished run leaves it: its outputs (a file or a folder of one) and its stamp."""
    hasher = Hasher()
    for name in names:
        step = BY_NAME[name]
        for o in step.outputs:
            path = _resolve(o, out)
            if o.startswith("@data/"):
                path.mkdir(parents=True)
                (path / "manifest.jsonl").write_text(name)
            else:
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_text(name)
        pipeline.write_stamp(out, step, pipeline.step_key(step, out, hasher), 1.0, hasher)


@pytest.fixture
def run_dir(tmp_path):
    out = tmp_path / "run"
    (out / ".pipeline").mkdir(parents=True)
    _finish(out, FAR_CHAIN)
    (out / ".pipeline" / "near_base.started").write_text("its key")  # in flight, with its checkpoint
    (out / "ckpt" / "near_base.pt.ckpt").write_text("checkpoint")
    return out


def _plan(out, only=None):
    recorded = pipeline.recorded_outputs(out, STEPS)
    return pipeline.plan_remakes(STEPS, out, Hasher(recorded), only, set())


def test_a_finished_steps_absent_outputs_keep_it_up_to_date_and_are_re_made_only_for_a_step_to_run(run_dir):
    shutil.rmtree(run_dir / "data")
    hasher = Hasher(pipeline.recorded_outputs(run_dir, STEPS))
    far_train = BY_NAME["far_train"]
    assert pipeline.up_to_date(far_train, run_dir, pipeline.step_key(far_train, run_dir, hasher))
    # far_hn3 reads far_train, far_val, far_hard and far_hard_low (all absent); far_base..far_hn2 are here
    assert _plan(run_dir) == {"far_train", "far_val", "far_hard", "far_hard_low"}
    assert _plan(run_dir, only={"near_base"}) == set()  # the near chain reads none of them
    (run_dir / "ckpt" / "far_hn2.pt").unlink()  # a weights file gone and recorded: re-made as a dataset is
    assert "far_hn2" in _plan(run_dir, only={"far_mined"})


def test_an_output_gone_without_a_record_makes_its_step_stale(run_dir):
    stamp = run_dir / ".pipeline" / "far_val.json"
    old = json.loads(stamp.read_text())
    del old["outputs"]  # as an older pipeline wrote it
    stamp.write_text(json.dumps(old))
    shutil.rmtree(run_dir / "data" / "far_val")
    step = BY_NAME["far_val"]
    assert not pipeline.up_to_date(step, run_dir, pipeline.step_key(step, run_dir, Hasher()))


def test_a_pack_carries_stamps_checkpoints_and_what_a_step_to_run_reads_and_no_datasets(run_dir, tmp_path):
    manifest = pipeline_state.pack(pipeline.graph(pipeline.FULL), run_dir, tmp_path / "state.tar")
    assert manifest["finished"] == FAR_CHAIN and manifest["in_flight"] == ["near_base"]
    with tarfile.open(tmp_path / "state.tar") as tar:
        names = set(tar.getnames())
    assert {f".pipeline/{n}.json" for n in FAR_CHAIN} <= names
    assert {".pipeline/near_base.started", "ckpt/near_base.pt.ckpt", "ckpt/far_hn2.pt"} <= names  # far_mined's
    assert not any(n.startswith("data/") for n in names)
    assert "ckpt/far_base.pt" not in names and "ckpt/far_hn.pt" not in names  # only finished steps read them


def test_an_unpacked_run_is_the_packed_one_less_its_datasets(run_dir, tmp_path):
    state = tmp_path / "state.tar"
    pipeline_state.pack(pipeline.graph(pipeline.FULL), run_dir, state)
    stamps = {p.name: p.read_text() for p in (run_dir / ".pipeline").glob("*.json")}
    shutil.rmtree(run_dir)  # the machine, gone
    pipeline.main(["--out", str(run_dir), "--unpack", str(state)])
    assert {p.name: p.read_text() for p in (run_dir / ".pipeline").glob("*.json")} == stamps
    assert (run_dir / "ckpt" / "near_base.pt.ckpt").read_text() == "checkpoint"
    assert not (run_dir / "data").exists()
    assert "outputs not here" in pipeline.state(BY_NAME["far_train"], run_dir)
    assert pipeline.state(BY_NAME["near_base"], run_dir).startswith("started, not finished")
    assert _plan(run_dir) == {"far_train", "far_val", "far_hard", "far_hard_low"}


def test_unpacking_elsewhere_over_a_run_or_from_a_wrong_file_is_refused(run_dir, tmp_path):
    state = tmp_path / "state.tar"
    pipeline_state.pack(pipeline.graph(pipeline.FULL), run_dir, state)
    with pytest.raises(SystemExit, match="holds the run of .*/run, not .*/other: unpack it there"):
        pipeline_state.unpack(state, tmp_path / "other")
    with pytest.raises(SystemExit, match="already holds a run"):
        pipeline_state.unpack(state, run_dir)
    (tmp_path / "junk.tar").write_bytes(b"not a tar")
    with pytest.raises(SystemExit, match="junk.tar is not a packed pipeline run"):
        pipeline_state.unpack(tmp_path / "junk.tar", run_dir)


def test_a_run_in_progress_is_not_packed(run_dir, tmp_path):
    with (run_dir / ".pipeline" / "near_base.lock").open("a") as held:
        fcntl.flock(held, fcntl.LOCK_EX)
        with pytest.raises(SystemExit, match="step near_base is running"):
            pipeline_state.pack(pipeline.graph(pipeline.FULL), run_dir, tmp_path / "state.tar")
    assert not (tmp_path / "state.tar").exists()


def test_pack_and_unpack_are_one_at_a_time(capsys):
    with pytest.raises(SystemExit):
        pipeline.parse_args(["--pack", "a.tar", "--unpack", "b.tar"])
    assert "one at a time" in capsys.readouterr().err
