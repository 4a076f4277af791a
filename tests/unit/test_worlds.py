"""The benchmark's worlds figure (experiments.worlds): every preset and variation, each visibly its own."""
from __future__ import annotations

import numpy as np
import pytest

from experiments.analysis.worlds import VARIATIONS, figure, panels, parse_args
from world.camera import WEATHER_PRESETS


def test_every_preset_and_variation_gets_a_distinct_panel(tmp_path):
    items = panels(scene_seed=7, height_m=45.0)
    assert [t for t, _ in items] == [*WEATHER_PRESETS, *VARIATIONS]
    clear = items[0][1].astype(int)
    for title, img in items[1:]:
        changed = (np.abs(img.astype(int) - clear).max(axis=2) > 30).sum()  # pixels visibly other than clear's; the pad is ~900 px
        assert changed > 100, f"{title} looks like clear ({changed} px differ)"
    figure(items, tmp_path / "w.png")
    assert (tmp_path / "w.png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.parametrize("argv", [["--scene-seed", "20000"], ["--height-m", "nan"], ["--height-m", "1"]])
def test_bad_options_are_refused(argv, capsys):
    with pytest.raises(SystemExit):
        parse_args(argv)
    assert argv[0] in capsys.readouterr().err
