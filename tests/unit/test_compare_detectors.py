"""A reproduction's test-set numbers judged against the shipped experts' (experiments.compare_detectors)."""
from __future__ import annotations

import copy
import json

import pytest

from experiments.training.compare_detectors import main, parse_args
from tests.conftest import ROOT

SHIPPED = ROOT / "docs" / "results" / "detectors"


def write(folder, metrics: dict) -> None:
    for expert, m in metrics.items():
        (folder / expert).mkdir(parents=True, exist_ok=True)
        (folder / expert / "metrics.json").write_text(json.dumps(m))


@pytest.fixture
def shipped() -> dict:
    return {e: json.loads((SHIPPED / e / "metrics.json").read_text()) for e in ("far", "near")}


def run(tmp_path, capsys, ours: dict, *extra) -> tuple[int, list[str]]:
    write(tmp_path / "ours", ours)
    code = main(parse_args(["--ours", str(tmp_path / "ours"), "--shipped", str(SHIPPED), *extra]))
    return code, capsys.readouterr().out.strip().splitlines()


def test_the_shipped_numbers_match_themselves(tmp_path, capsys, shipped):
    code, out = run(tmp_path, capsys, shipped)
    n = len(shipped["far"]["bands"]) + len(shipped["near"]["bands"])
    assert code == 0 and out[-1] == f"within={n}/{n} max_abs_diff=0.0000"


def test_a_band_off_by_more_than_the_tolerance_fails_and_is_marked(tmp_path, capsys, shipped):
    ours = copy.deepcopy(shipped)
    band = next(iter(ours["near"]["bands"]))
    ours["near"]["bands"][band]["map50"] -= 0.02
    ours["far"]["bands"][band]["map50"] += 0.005  # inside 0.01
    code, out = run(tmp_path, capsys, ours, "--out", str(tmp_path / "cmp.md"))
    n = len(shipped["far"]["bands"]) + len(shipped["near"]["bands"])
    assert code == 1 and out[-1] == f"within={n - 1}/{n} max_abs_diff=0.0200"
    row = next(line for line in out if line.startswith(f"| near | {band} |"))
    assert "**no**" in row and "-0.0200" in row
    assert (tmp_path / "cmp.md").read_text().splitlines()[-1] == out[-1]
    code, out = run(tmp_path, capsys, ours, "--tolerance", "0.03")
    assert code == 0


def test_another_test_set_is_refused_naming_what_differs(tmp_path, capsys, shipped):
    ours = copy.deepcopy(shipped)
    ours["far"]["test_seed"] = 1
    with pytest.raises(SystemExit, match="far: not the same test set .*test_seed"):
        run(tmp_path, capsys, ours)


@pytest.mark.parametrize("content", [None, "{not json"])
def test_a_missing_or_corrupt_metrics_file_is_named(tmp_path, capsys, shipped, content):
    write(tmp_path / "ours", shipped)
    path = tmp_path / "ours" / "near" / "metrics.json"
    path.unlink() if content is None else path.write_text(content)
    with pytest.raises(SystemExit, match=f"{path}: (no such file|not a readable metrics file)"):
        main(parse_args(["--ours", str(tmp_path / "ours"), "--shipped", str(SHIPPED)]))


def test_a_bad_tolerance_is_refused(capsys):
    with pytest.raises(SystemExit):
        parse_args(["--ours", "x", "--tolerance", "nan"])
    assert "--tolerance" in capsys.readouterr().err


def test_curves_put_two_trainings_side_by_side(tmp_path, capsys):
    import torch

    hist = [{"epoch": 1, "loss": {}}, {"epoch": 2, "loss": {}, "val": {"map50": 0.5}},
            {"epoch": 4, "loss": {}, "val": {"map50": 0.75}}]
    torch.save({"meta": {"history": hist}}, tmp_path / "a.pt")  # a weights file keeps it in its meta
    torch.save({"history": hist[:2] + [{"epoch": 3, "val": {"map50": 0.6}}]}, tmp_path / "b.pt.ckpt")  # a checkpoint
    assert main(parse_args(["--curves", str(tmp_path / "a.pt"), str(tmp_path / "b.pt.ckpt")])) == 0
    rows = capsys.readouterr().out.strip().splitlines()[2:]
    assert rows == ["| 2 | 0.500 | 0.500 | +0.000 |", "| 3 | - | 0.600 | - |", "| 4 | 0.750 | - | - |"]


def test_curves_name_a_file_without_a_history(tmp_path):
    (tmp_path / "x.pt").write_text("not torch")
    with pytest.raises(SystemExit, match="x.pt: no training history in it"):
        main(parse_args(["--curves", str(tmp_path / "x.pt"), str(tmp_path / "x.pt")]))


def test_one_of_ours_or_curves_is_needed(capsys):
    for argv in ([], ["--ours", "d", "--curves", "a", "b"]):
        with pytest.raises(SystemExit):
            parse_args(argv)
        assert "--ours DIR" in capsys.readouterr().err
