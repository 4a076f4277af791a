"""experiments.pipeline --quick: the whole graph from nothing to both experts' weights, exported files,
calibration, evaluation and model card, at tiny sizes; then up to date, resumable after a crash; its last steps
again two at a time (``--parallel 2``, each in its own process: why this file is in the live lane), stamped as
in order, a failed step of a parallel run named while the other branch finishes, and a run packed, its folder
lost and the run gone on from the pack (re-making the datasets it reads)."""
from __future__ import annotations

import json
import shutil

import pytest
import torch

from detector.backends import load_expert
from detector.expert import Expert, load_weights
from experiments.training import model_card, pipeline


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("pipeline")
    return out, pipeline.main(["--quick", "--out", str(out)])


def test_the_quick_graph_makes_every_file_from_nothing(quick):
    out, done = quick
    assert set(done.values()) == {"ran"} and len(done) == len(pipeline.graph(pipeline.QUICK).steps)
    for e in ("far", "near"):
        ex = Expert(str(out / "weights" / f"{e}.pt"), input_size=None)
        assert not ex.calibration.identity  # the calibrated copy is the shipped kind of file
        assert load_expert(out / "weights" / f"{e}.pt", "onnxruntime").backend == "onnxruntime"  # made from it
        assert json.loads((out / "docs/results/detectors" / e / "metrics.json").read_text())["overall"]
    card = (out / "weights" / "MODEL_CARD.md").read_text()
    assert "## far expert" in card and "confidence calibrated" in card


def test_a_second_run_finds_everything_up_to_date_and_a_crash_loses_only_its_step(quick, monkeypatch):
    out, _ = quick
    again = pipeline.main(["--quick", "--out", str(out)])
    assert set(again.values()) == {"up to date"}
    (out / "weights" / "MODEL_CARD.md").unlink()  # an output gone: its step runs again, nothing else

    def crash(argv):
        raise RuntimeError("killed")

    monkeypatch.setattr(model_card, "main", crash)
    with pytest.raises(RuntimeError, match="killed"):
        pipeline.main(["--quick", "--out", str(out)])
    monkeypatch.undo()
    resumed = pipeline.main(["--quick", "--out", str(out)])
    assert [s for s, how in resumed.items() if how == "ran"] == ["model_card"]
    assert (out / "weights" / "MODEL_CARD.md").is_file()


LAST = "export_far,export_near,eval_far,eval_near,model_card"  # two branches, then the step that reads both


def test_a_parallel_run_keeps_the_order_that_matters_and_stamps_as_a_sequential_one(quick):
    out, _ = quick
    done = pipeline.main(["--quick", "--out", str(out), "--parallel", "2", "--only", LAST, "--force", LAST])
    assert set(done.values()) == {"ran"} and set(done) == set(LAST.split(","))
    card = (out / "weights" / "MODEL_CARD.md").stat().st_mtime
    assert all(card >= (out / "weights" / f"{e}.onnx").stat().st_mtime for e in ("far", "near"))
    assert set(pipeline.main(["--quick", "--out", str(out)]).values()) == {"up to date"}


def test_a_failed_step_of_a_parallel_run_is_named_and_the_other_branch_finishes(quick):
    out, _ = quick
    weights = out / "weights"
    good = (weights / "near.pt").read_bytes()
    (weights / "near.pt").write_bytes(b"not a torch file")  # the near steps after calibration fail on it
    for e in ("far", "near"):
        (weights / f"{e}.onnx").unlink()
    with pytest.raises(RuntimeError, match=r"pipeline step (export|eval)_near failed .*not a readable torch weights"):
        pipeline.main(["--quick", "--out", str(out), "--parallel", "2", "--only", LAST])  # its cause, from its log
    assert (weights / "far.onnx").is_file() and not (weights / "near.onnx").exists()
    (weights / "near.pt").write_bytes(good)
    done = pipeline.main(["--quick", "--out", str(out)])
    ran = {s for s, how in done.items() if how == "ran"}  # eval_near ran only if it started before the failure
    assert "export_near" in ran and ran <= {"export_near", "eval_near", "model_card"}


NEAR_W3_READS = {"near_train", "near_val", "near_hard", "near_weather", "near_glare", "near_occluded",
                 "near_w1_mined_a", "near_w1_mined_b", "near_w2_mined_a", "near_w2_mined_b"}


def test_a_packed_run_goes_on_after_its_folder_is_lost_re_making_only_what_it_reads(quick, tmp_path):
    """near_w3 (the near chain's last training) not run yet: the run packed, its folder lost, unpacked, and the
    run goes on: the datasets near_w3 reads (and the pools its mined sets came from) are re-made as they were
    (else the re-made step fails), near_w3 trains to the weights it trained to before, nothing else runs."""
    out, _ = quick
    shutil.copytree(out, tmp_path / "kept")
    try:
        want = load_weights(out / "ckpt" / "near.pt")[0].state_dict()
        (out / ".pipeline" / "near_w3.json").unlink()
        pipeline.main(["--quick", "--out", str(out), "--pack", str(tmp_path / "state.tar")])
        shutil.rmtree(out)
        pipeline.main(["--quick", "--out", str(out), "--unpack", str(tmp_path / "state.tar")])
        assert not (out / "data").exists() and (out / "ckpt" / "near_w2.pt").is_file()
        done = pipeline.main(["--quick", "--out", str(out), "--only", "near_w3", "--parallel", "2"])
        assert set(done) == NEAR_W3_READS | {"near_pool", "near_pool2", "near_w3"}
        assert set(done.values()) == {"ran"}
        got = load_weights(out / "ckpt" / "near.pt")[0].state_dict()
        assert all(torch.equal(want[k], got[k]) for k in want), "trained otherwise on the re-made datasets"
    finally:
        shutil.rmtree(out, ignore_errors=True)
        shutil.copytree(tmp_path / "kept", out)


def test_a_changed_input_runs_what_depends_on_it(quick):
    out, _ = quick
    pool = out / "data" / "near_pool2" / "manifest.jsonl"
    pool.write_text(pool.read_text() + "\n")  # the pool's content changed: the mining of it is stale
    done = pipeline.main(["--quick", "--out", str(out), "--only", "near_mined_b,near_mined_a"])
    assert done == {"near_mined_a": "up to date", "near_mined_b": "ran"}


def test_unknown_steps_are_named(capsys):
    with pytest.raises(SystemExit):
        pipeline.parse_args(["--only", "far_base,nope"])
    assert "--only: unknown steps ['nope']" in capsys.readouterr().err
