"""experiments.soak's arithmetic: samples of /proc, growth after the warm-up, restarts by pid, the worst of each."""
from __future__ import annotations

import os

from experiments.landing.soak import growth, sample, summarise


def _rows(rss: list[float], fds: list[int], pids: list[int] | None = None, stack: str = "s1") -> list[dict]:
    pids = pids or [7] * len(rss)
    return [{"stack": stack, "row": {"trial": f"t{i}", "success": i % 3 != 0},
             "procs": {"fusion": {"pid": p, "rss_mb": r, "fds": f}, "router": None}}
            for i, (r, f, p) in enumerate(zip(rss, fds, pids))]


def test_sample_reads_this_process_and_none_for_a_missing_one():
    me = sample(os.getpid())
    assert me["pid"] == os.getpid() and me["rss_mb"] > 1 and me["fds"] >= 3
    assert sample(None) is None and sample(2 ** 22 + 12345) is None


def test_growth_compares_the_last_window_with_the_one_after_the_warmup():
    assert growth([100.0] * 29, 10) is None  # too few samples
    values = [50.0] * 10 + [100.0] * 10 + [103.0] * 10  # the first ten (warming up) do not count
    assert growth(values, 10) == 3.0


def test_summary_finds_a_leak_a_restart_and_the_landings():
    flat = _rows([100.0] * 30, [20] * 30)
    s = summarise(flat, 10)
    assert s["trials"] == 30 and s["landed"] == 20 and s["restarts"] == 0
    assert s["worst_rss_growth_pct"] == 0.0 and s["worst_fd_growth"] == 0
    leak = _rows([100.0] * 20 + [110.0] * 10, [20] * 20 + [26] * 10, pids=[7] * 25 + [8] * 5)
    s = summarise(leak, 10)
    assert s["worst_rss_growth_pct"] == 10.0 and s["worst_fd_growth"] == 6 and s["restarts"] == 1
    assert s["processes"]["fusion@s1"]["restarts"] == 1 and "router@s1" in s["processes"]


def test_each_stack_run_is_judged_on_its_own():
    rows = _rows([100.0] * 30, [20] * 30) + _rows([200.0] * 30, [30] * 30, stack="s2")
    s = summarise(rows, 10)
    assert s["worst_rss_growth_pct"] == 0.0 and set(s["processes"]) == {"fusion@s1", "router@s1", "fusion@s2",
                                                                         "router@s2"}


def test_a_run_continues_only_with_resume(tmp_path):
    import pytest

    from experiments.analysis.stats import rows_to_resume

    path = tmp_path / "out" / "soak.jsonl"
    assert rows_to_resume(path, False) == [] and path.parent.is_dir()
    path.write_text('{"trial": "t0"}\n')
    assert rows_to_resume(path, True) == [{"trial": "t0"}]
    with pytest.raises(SystemExit, match="exists; pass --resume"):
        rows_to_resume(path, False)


def test_the_starts_are_the_papers_unless_z0_gives_other_altitudes():
    import pytest

    from experiments.landing.soak import parse_args, plan
    from experiments.landing.trials import PAPER_PROTOCOL

    paper = plan(8, 3)
    assert sorted({s["z"] for s in paper}) == sorted(PAPER_PROTOCOL["z0"])
    low = plan(8, 3, parse_args(["--trials", "8", "--seed", "3", "--z0", "30,34"]).z0)
    assert {s["z"] for s in low} == {30.0, 34.0}
    x0, y0 = PAPER_PROTOCOL["x0"], PAPER_PROTOCOL["y0"]
    assert all(x0[0] <= s["x"] <= x0[1] and y0[0] <= s["y"] <= y0[1] for s in low)  # the paper's start box
    assert len({s["scene_seed"] for s in low}) > 1  # a city each
    with pytest.raises(SystemExit):
        parse_args(["--trials", "8", "--seed", "3", "--z0", "30,nan"])


def test_report_only_summarises_a_soak_without_flying_and_refuses_a_missing_one(tmp_path, capsys):
    import json

    import pytest

    from experiments.landing.soak import main

    out = tmp_path / "soak"
    out.mkdir()
    rows = _rows([100.0] * 20 + [102.0] * 10, [20] * 30)
    (out / "soak.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    result = main(["--trials", "300", "--seed", "1", "--out", str(out), "--report-only"])
    assert result["trials"] == 30 and result["planned"] == 300 and result["worst_rss_growth_pct"] == 2.0
    assert json.loads((out / "summary.json").read_text())["landed"] == 20 and (out / "soak.png").stat().st_size
    assert "trials=30 landed=20 restarts=0 worst_rss_growth_pct=2.0 worst_fd_growth=0" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="--report-only: .*soak.jsonl not found"):
        main(["--trials", "3", "--seed", "1", "--out", str(tmp_path / "none"), "--report-only"])


def test_a_stop_between_landings_keeps_the_rows_flown_and_flies_no_more(tmp_path, monkeypatch):
    """The loop alone (the stack and its landings replaced): a stop set during the second landing ends the
    soak after it, both rows on disk."""
    import argparse
    import threading

    from experiments.landing import soak as soak_mod

    stop, flown = threading.Event(), []

    class Stack:
        def pids(self):
            return {"fusion": os.getpid()}

    class Runner:
        stack = Stack()

        def __init__(self, *a, **kw):
            pass

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

    def fly(runner, start, time_limit_s):
        flown.append(start["trial"])
        if len(flown) == 2:
            stop.set()
        return {"trial": start["trial"], "outcome": "touchdown", "success": True, "error_m": 0.1}

    monkeypatch.setattr(soak_mod, "LandingRunner", Runner)
    monkeypatch.setattr(soak_mod, "fly", fly)
    out = tmp_path / "s"
    a = argparse.Namespace(trials=5, seed=1, z0=(45.0,), out=out, resume=False, time_limit_s=150)
    soak_mod.soak(a, out / "soak.jsonl", stop)
    assert flown == ["t000", "t001"]
    assert [r["row"]["trial"] for r in soak_mod.stats.load_rows(out / "soak.jsonl")] == flown
