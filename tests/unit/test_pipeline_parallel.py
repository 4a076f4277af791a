"""The pipeline's parallel scheduler (experiments.training.pipeline_parallel): which steps wait on which, which
go first, and how many run at once on the cores given. The real run of it is tests/live/test_pipeline.py."""
from __future__ import annotations

import fcntl

import pytest

from experiments.training import pipeline, pipeline_parallel as pp

STEPS = pipeline.graph(pipeline.FULL).steps
DEPS = pp.dependencies(STEPS)
BY_NAME = {s.name: s for s in STEPS}


def test_a_step_waits_on_the_steps_that_write_what_it_reads():
    assert DEPS["far_base"] == {"far_train", "far_val"}
    assert DEPS["far_mined"] == {"far_hn2", "far_pool"}
    assert {"eval_far", "eval_near", "export_far", "export_near"} <= DEPS["model_card"]  # a folder of their outputs
    assert DEPS["calibrate"] == {"far_w3", "near_w3"}
    assert all(not d for n, d in DEPS.items() if BY_NAME[n].tool == "make_dataset")


def test_the_two_experts_chains_are_independent_until_calibration():
    for name, deps in DEPS.items():
        if name.startswith("near_"):
            assert not any(d.startswith("far_") for d in deps), name
        if name.startswith("far_"):
            assert not any(d.startswith("near_") for d in deps), name


def test_every_dependency_comes_earlier_so_the_sequential_order_is_valid():
    seen = set()
    for step in STEPS:
        assert DEPS[step.name] <= seen, step.name
        seen.add(step.name)


def test_the_cost_is_the_steps_torch_threads_at_most_the_cores():
    assert pp.cost(BY_NAME["far_base"], 2) == 1 and pp.cost(BY_NAME["far_final"], 2) == 2
    assert pp.cost(BY_NAME["far_final"], 1) == 1 and pp.cost(BY_NAME["far_train"], 4) == 1


def test_the_longest_chain_of_work_goes_first():
    rank = pp.priorities(STEPS, DEPS)
    done = {n for n, d in DEPS.items() if not d and n.endswith(("_train", "_val"))}
    assert pp.ready(STEPS, DEPS, done, {}, 2, rank)[0].name == "far_base"  # far has one training step more
    late = ("far_pool", "near_pool2", "far_high2", "far_weather", "far_glare", "near_weather", "near_occluded")
    assert min(rank["far_base"], rank["near_base"]) > max(rank[n] for n in late)
    assert pp.ready(STEPS, DEPS, set(), {}, 2)[0].name == "far_train"  # without ranks: the graph's order


def _ancestors(*names) -> set[str]:
    todo, seen = list(names), set()
    while todo:
        for d in DEPS[todo.pop()] - seen:
            seen.add(d)
            todo.append(d)
    return seen


def test_steps_start_only_while_their_costs_fit_the_cores():
    rank = pp.priorities(STEPS, DEPS)
    datasets = {n for n, s in BY_NAME.items() if s.tool == "make_dataset"}
    finished = _ancestors("far_final", "near_hn") | datasets  # far_final (2 threads) and near_hn (1) may start
    assert {s.name for s in pp.ready(STEPS, DEPS, finished, {}, 3, rank)} == {"far_final", "near_hn"}
    # near_hn heads the longer chain; far_final's 2 threads do not fit beside it on 2 cores, nor on 1
    assert [s.name for s in pp.ready(STEPS, DEPS, finished, {}, 2, rank)] == ["near_hn"]
    assert [s.name for s in pp.ready(STEPS, DEPS, finished, {}, 1, rank)] == ["near_hn"]
    finished.add("near_hn")
    assert [s.name for s in pp.ready(STEPS, DEPS, finished, {"near_mined": 1}, 2, rank)] == []  # one core busy


def test_a_step_whose_cost_exceeds_the_cores_still_runs_when_nothing_else_does():
    big = STEPS[0].__class__("big", "train_expert", ("--threads", "8"))
    assert [s.name for s in pp.ready([big], {"big": set()}, set(), {}, 2)] == ["big"]
    assert pp.ready([big], {"big": set()}, set(), {"other": 1}, 2) == []


def test_a_failed_steps_cause_is_its_last_error_line_else_its_last_line(tmp_path):
    out = tmp_path / "far_hn.log"
    out.write_bytes(b"epoch 1:  10%|#  | 1/10\repoch 1:  20%|## | 2/10\n"
                    b"2026-12-18 10:00:00,000 ERROR export: w.pt: not a readable torch weights file\n"
                    b"Traceback (most recent call last):\nRuntimeError: step far_hn: export exited 1\n")
    assert pp.cause(out).endswith("ERROR export: w.pt: not a readable torch weights file")
    out.write_bytes(b"epoch 1:  10%|#  | 1/10\repoch 1:  20%|## | 2/10\r")
    assert pp.cause(out) == "epoch 1:  20%|## | 2/10"
    assert pp.cause(tmp_path / "none.log") == "(no output)"


def test_status_reads_each_steps_state_from_its_files(tmp_path):
    (tmp_path / pp.STAMPS).mkdir()
    far, near, calib = BY_NAME["far_base"], BY_NAME["near_base"], BY_NAME["calibrate"]
    (tmp_path / pp.STAMPS / "far_base.json").write_text('{"key": "k", "seconds": 3900.0, "finished": "T1"}')
    (tmp_path / "ckpt").mkdir()
    (tmp_path / "ckpt" / "far_base.pt").write_text("its output")
    (tmp_path / pp.STAMPS / "near_base.started").write_text("k")
    pp.child_log(tmp_path, "near_base").write_bytes(b"near epoch 3/20:  39%|###\rnear epoch 3/20:  40%|####\r")
    assert pipeline.state(far, tmp_path) == "finished T1 in 65.0 min"
    assert pipeline.state(near, tmp_path).endswith("last output: near epoch 3/20:  40%|####")
    assert pipeline.state(calib, tmp_path) == "not run"
    (tmp_path / "ckpt" / "far_base.pt").unlink()  # gone, and its stamp (an older pipeline's) recorded no hash
    assert pipeline.state(far, tmp_path) == "finished T1 in 65.0 min; outputs gone (it runs again)"
    (tmp_path / pp.STAMPS / "calibrate.json").write_text("{half written")
    assert pipeline.state(calib, tmp_path) == "not run"


def test_status_prints_every_step_and_runs_nothing(tmp_path, capsys):
    assert pipeline.main(["--status", "--out", str(tmp_path)]) == {}
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == len(STEPS) and all(ln.endswith(": not run") for ln in lines)
    assert not (tmp_path / pp.STAMPS).exists()  # nothing written


def test_a_step_running_elsewhere_is_refused_and_nothing_is_touched(tmp_path):
    (tmp_path / pp.STAMPS).mkdir()
    card = tmp_path / "weights" / "MODEL_CARD.md"  # model_card's output: a run would remove it first
    card.parent.mkdir()
    card.write_text("kept")
    with (tmp_path / pp.STAMPS / "model_card.lock").open("a") as held:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)  # another pipeline running the step
        with pytest.raises(RuntimeError, match="step model_card is running in another process"):
            pipeline.run_step(BY_NAME["model_card"], tmp_path, "key")
    assert card.read_text() == "kept" and not (tmp_path / pp.STAMPS / "model_card.started").exists()
