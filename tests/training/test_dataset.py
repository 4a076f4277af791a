"""The detector datasets: labels, pad-free frames, altitudes, seed splits, CLI.

``write_dataset`` renders a few frames per regime into a temporary folder;
the tests read the files back like a trainer would (YOLO label lines, the
manifest, data.yaml) and check them against the scene itself: the same
pose, rendered again with the pad's marking recoloured, shows the marking
only inside the labelled box.
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from experiments.training.make_dataset import (REGIMES, SPLIT_SEEDS, TRIAL_SEEDS_END, SampleSource, parse_args,
                                               random_weather, write_dataset)
from world.camera import CameraModel, Renderer, Weather, pad_box

CAM = CameraModel()
N = 12  # frames per written dataset (one scene)
REPLAYED = 48  # draws of write_dataset's stream checked against the scene (four scenes)
DRAWS = 200  # frames drawn to measure the share of pad-free frames (NEGATIVE_FRACTION 0.25: the floor is 1.6 sd below)
MIN_NEGATIVE_SHARE = 0.20  # the spec's floor on pad-free frames
# Marking pixels (centres at i + 0.5, the labels' convention) may lie this far outside the box:
# anti-aliased edges bleed about 1 px, and OpenCV draws with pixel centres at integers (0.5 px).
EDGE_PX = 2.0
COVERAGE = 0.25  # a pixel shows the marking when it is at least this much covered by it
CLEAN = Weather(noise=0.0)  # no sensor noise: two renders differ only where the scene differs
MARK_RGB = (255, 0, 255)  # recolour of the pad marking; in no palette of the scene


def read_manifest(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "manifest.jsonl").read_text().splitlines() if line.strip()]


def read_label(path: Path) -> tuple[float, float, float, float] | None:
    """A YOLO label file -> (u, v, w, h) px of the frame, None when empty (pad-free)."""
    lines = [ln.split() for ln in path.read_text().splitlines() if ln.strip()]
    if not lines:
        return None
    assert len(lines) == 1, f"{path}: one helipad per frame, got {len(lines)} lines"
    cls, cx, cy, w, h = lines[0]
    assert cls == "0", f"{path}: class {cls}, expected 0 (helipad)"
    vals = [float(x) for x in (cx, cy, w, h)]
    assert all(0.0 <= x <= 1.0 for x in vals), f"{path}: values not normalised: {vals}"
    return vals[0] * CAM.width, vals[1] * CAM.height, vals[2] * CAM.width, vals[3] * CAM.height


def _marking_polys(scene) -> list[int]:
    """Indices of the polygons painted on the pad (deck and marking), bottom to top."""
    pad = scene.pad
    on_pad = []
    for k, (verts, rgb, layer) in enumerate(scene.polys):
        if layer != 2:
            continue
        z = verts[:, 2]
        near = np.hypot(verts[:, 0] - pad.x, verts[:, 1] - pad.y).max() <= pad.size * 0.75
        if near and z.min() >= pad.z + 0.015 and z.max() <= pad.z + 0.06:
            on_pad.append(k)
    assert on_pad, "found no marking polygons on the pad"
    return on_pad


def _mark_rgb(scene) -> tuple:
    return tuple(scene.polys[_marking_polys(scene)[-1]][1])  # the letter, drawn last, has the marking's colour


def marking_scene(scene):
    """The same scene with the pad's marking (the mark-coloured polygons on the pad) recoloured."""
    mark = _mark_rgb(scene)
    polys = list(scene.polys)
    for k in _marking_polys(scene):
        if tuple(polys[k][1]) == tuple(mark):
            polys[k] = (polys[k][0], MARK_RGB, polys[k][2])
    return dataclasses.replace(scene, polys=polys)


_RENDERERS: dict[int, tuple[Renderer, Renderer]] = {}  # the last scene's pair (frames come scene by scene)


def marking_pixels(scene, pose) -> np.ndarray:
    """(N, 2) pixel (u, v) where the pad's marking is visible from ``pose``."""
    if id(scene) not in _RENDERERS:
        _RENDERERS.clear()
        _RENDERERS[id(scene)] = (Renderer(scene, CAM), Renderer(marking_scene(scene), CAM))
    plain, marked = _RENDERERS[id(scene)]
    a, b = plain.render(pose, CLEAN).astype(int), marked.render(pose, CLEAN).astype(int)
    contrast = np.abs(np.subtract(MARK_RGB, _mark_rgb(scene))).max()
    vs, us = np.nonzero(np.abs(a - b).max(axis=2) > COVERAGE * contrast)
    return np.stack([us + 0.5, vs + 0.5], 1)


@pytest.fixture(scope="module", params=sorted(REGIMES))
def written(request, tmp_path_factory):
    """(regime, out dir, manifest rows, samples): ``N`` frames written by write_dataset, and
    ``REPLAYED`` draws of the same stream (seed 0) replayed in step, each with its scene."""
    regime = request.param
    out = tmp_path_factory.mktemp(f"ds_{regime}")
    write_dataset(regime, n=N, out=out, split="train")
    rows = read_manifest(out)
    first = rows[0]["scene_seed"]  # the split's first scene
    # write_dataset draws from SampleSource(regime, first, default_rng([seed, first])); the
    # reproducibility test below checks that this replay stays in step with the files.
    src = SampleSource(regime, first, np.random.default_rng([0, first]), CAM)
    samples = []
    for _ in range(REPLAYED):
        s = src.draw()
        samples.append((s, src.renderer.scene))
    return regime, out, rows, samples


def test_files_and_data_yaml(written):
    regime, out, rows, _ = written
    assert len(rows) == N
    data = yaml.safe_load((out / "data.yaml").read_text())
    assert data["nc"] == 1 and data["names"] == {0: "helipad"}
    assert data["regime"] == regime
    assert data["altitude_m"] == list(REGIMES[regime])
    assert data["frame_size"] == [CAM.width, CAM.height]
    assert Path(data["path"]) == out.resolve() and data["train"] == "images"
    for row in rows:
        img = cv2.imread(str(out / row["image"]))
        assert img is not None and img.shape == (CAM.height, CAM.width, 3), row["image"]
        label = out / "labels" / (Path(row["image"]).stem + ".txt")
        assert label.exists(), f"no label file for {row['image']}"


def test_dataset_is_reproducible(written):
    """The same seed draws the same frames: the replayed stream matches the files byte for byte."""
    _, out, rows, samples = written
    for row, (s, scene) in zip(rows, samples):
        assert s.meta["scene_seed"] == row["scene_seed"] == scene.seed
        assert np.allclose(s.meta["pose"], row["pose"], atol=1e-3)
        img = cv2.imread(str(out / row["image"]))[..., ::-1]
        assert np.array_equal(img, s.image), f"{row['image']} differs from a replay with the same seed"


def test_labels_round_trip(written):
    """label file (YOLO, normalised) -> px == manifest box_px == pad_box of the frame's pose."""
    _, out, rows, samples = written
    positives = 0
    for row, (s, scene) in zip(rows, samples):
        label = read_label(out / "labels" / (Path(row["image"]).stem + ".txt"))
        if row["box_px"] is None:
            assert label is None, f"{row['image']}: pad-free in the manifest but labelled {label}"
            continue
        positives += 1
        assert label is not None, f"{row['image']}: manifest has a box but the label file is empty"
        np.testing.assert_allclose(label, row["box_px"], atol=0.01, err_msg=row["image"])
        truth = pad_box(scene.pad, s.meta["pose"], CAM)
        np.testing.assert_allclose(truth, row["box_px"], atol=0.05, err_msg=row["image"])
    assert positives >= N // 2, f"only {positives} of {N} frames show the pad"


def test_labelled_pad_is_visible_and_inside_the_box(written):
    """Every labelled frame shows the pad's marking, and only inside its box (re-rendered, recoloured)."""
    regime, _, _, samples = written
    problems = []
    for i, (s, scene) in enumerate(samples):
        if s.box is None:
            continue
        u, v, w, h = s.box
        px = marking_pixels(scene, s.meta["pose"])
        if len(px) == 0:
            problems.append(f"draw {i} (scene {scene.seed}, {s.meta['altitude_m']} m): labelled "
                            f"{np.round(s.box, 1)} but the pad is hidden (no marking pixel in view)")
            continue
        inside = ((px[:, 0] >= u - w / 2 - EDGE_PX) & (px[:, 0] <= u + w / 2 + EDGE_PX) &
                  (px[:, 1] >= v - h / 2 - EDGE_PX) & (px[:, 1] <= v + h / 2 + EDGE_PX))
        if not inside.all():
            problems.append(f"draw {i}: {int((~inside).sum())} of {len(px)} marking pixels outside {np.round(s.box, 1)}")
    assert not problems, f"{regime}: " + "; ".join(problems)


def test_pad_free_frames_show_no_pad(written):
    regime, _, _, samples = written
    negatives = [(i, s, scene) for i, (s, scene) in enumerate(samples) if s.box is None]
    assert negatives, f"{regime}: no pad-free frame in {REPLAYED} draws"
    for i, s, scene in negatives:
        px = marking_pixels(scene, s.meta["pose"])
        assert len(px) == 0, f"{regime} draw {i}: pad-free frame shows {len(px)} pixels of the pad's marking"


def test_altitudes_inside_the_regime(written):
    regime, _, rows, samples = written
    lo, hi = REGIMES[regime]
    for row, (s, scene) in zip(rows, samples):
        assert lo - 1e-3 <= row["altitude_m"] <= hi + 1e-3, f"{row['image']}: {row['altitude_m']} m outside {lo}..{hi}"
        if row["box_px"] is not None:  # positives: height above the pad's roof
            assert s.meta["pose"][2] - scene.pad.z == pytest.approx(row["altitude_m"], abs=2e-3)


@pytest.mark.parametrize("regime", sorted(REGIMES))
def test_enough_pad_free_frames(regime):
    first = SPLIT_SEEDS["val"]
    src = SampleSource(regime, first, np.random.default_rng([0, first]), CAM)
    free = sum(src.draw().box is None for _ in range(DRAWS))
    assert free >= MIN_NEGATIVE_SHARE * DRAWS, f"{regime}: {free} of {DRAWS} frames pad-free, want >= 20 %"


def test_split_seeds_disjoint_and_unseen_by_trials(tmp_path):
    seeds: dict[tuple[str, str], set[int]] = {}
    for regime in sorted(REGIMES):
        for split in sorted(SPLIT_SEEDS):
            out = write_dataset(regime, n=N + 1, out=tmp_path / f"{regime}_{split}", split=split)  # two scenes
            seeds[regime, split] = {row["scene_seed"] for row in read_manifest(out)}
            assert len(seeds[regime, split]) == 2
    for key, s in seeds.items():
        assert min(s) >= TRIAL_SEEDS_END, f"{key}: scene seeds {sorted(s)} overlap the trials' 0..{TRIAL_SEEDS_END - 1}"
    keys = sorted(seeds)
    for i, a in enumerate(keys):
        for b in keys[i + 1:]:
            assert not seeds[a] & seeds[b], f"{a} and {b} share scene seeds {sorted(seeds[a] & seeds[b])}"
    # The splits start far enough apart that a large dataset stays disjoint too.
    starts = sorted(min(s) for s in seeds.values())
    assert min(np.diff(starts)) >= 10_000, f"split seed ranges start too close together: {starts}"


@pytest.mark.parametrize("argv", [
    ["--regime", "far", "--n", "0", "--out", "x"],
    ["--regime", "far", "--n", "-3", "--out", "x"],
    ["--regime", "medium", "--n", "5", "--out", "x"],
])
def test_cli_rejects_bad_values(argv, capsys):
    with pytest.raises(SystemExit) as e:
        parse_args(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert ("--n" in err) if "medium" not in argv else ("--regime" in err)


def _old_default_weather(rng):
    """random_weather as it was before night and rain: the shipped sets' draws must stay these."""
    kind = rng.choice(["clear", "haze", "dusk", "noise"], p=[0.4, 0.2, 0.2, 0.2])
    w = Weather(light=rng.uniform(0.8, 1.15), noise=rng.uniform(0.5, 4), exposure=rng.uniform(0.85, 1.2),
                blur_px=rng.choice([0.0, rng.uniform(1.5, 4.0)], p=[0.7, 0.3]), shadow=rng.uniform(0.25, 0.55))
    extra = {"haze": lambda: {"haze": rng.uniform(4, 14)},
             "dusk": lambda: {"light": rng.uniform(0.45, 0.7), "tint": (1.08, 0.86, 0.7)},
             "noise": lambda: {"noise": rng.uniform(6, 12)}}.get(str(kind), dict)()
    return str(kind), dataclasses.replace(w, **extra)


def test_the_default_weather_mix_draws_what_it_always_drew():
    new, old = np.random.default_rng(5), np.random.default_rng(5)
    for _ in range(200):
        assert random_weather(new) == _old_default_weather(old)


def test_night_and_rain_frames_are_darker_and_flatter_and_night_pads_may_be_lit():
    scene_src = SampleSource("near", SPLIT_SEEDS["val"] + 50_000, np.random.default_rng(0), CAM)
    renderer = scene_src._scene()
    pad = renderer.scene.pad
    pose = (pad.x, pad.y, pad.z + 20.0, 0.0, 0.0, 0.3)
    clear = renderer.render(pose, CLEAN, np.random.default_rng(1)).astype(float)
    rng = np.random.default_rng(2)
    nights = [random_weather(rng, ("night",)) for _ in range(30)]
    assert {k for k, _ in nights} == {"night"} and any(w.pad_lights for _, w in nights)
    assert any(w.pad_lights == 0 for _, w in nights)  # unlit pads too: lights are not the only cue
    for _, w in nights[:3]:
        img = renderer.render(pose, w, np.random.default_rng(3)).astype(float)
        assert img.mean() < 0.5 * clear.mean()
    kinds = {random_weather(rng, ("night", "rain"))[0] for _ in range(40)}
    assert kinds == {"night", "rain"}  # any other list is drawn uniformly
    _, rain = random_weather(np.random.default_rng(4), ("rain",))
    wet = renderer.render(pose, rain, np.random.default_rng(3)).astype(float)
    assert rain.rain > 0 and rain.contrast < 1 and wet.std() < clear.std()


def test_glare_frames_have_flare_and_mostly_a_shadow_band_across_the_pad():
    rng = np.random.default_rng(6)
    glares = [random_weather(rng, ("glare",))[1] for _ in range(40)]
    assert all(0.3 <= w.flare <= 1.0 and w.exposure >= 1.0 for w in glares)
    banded = [w.pad_shadow > 0 for w in glares]
    assert any(banded) and not all(banded)  # the band is one cue of a low sun, not always there
    scene_src = SampleSource("near", SPLIT_SEEDS["val"] + 50_000, np.random.default_rng(0), CAM)
    renderer = scene_src._scene()
    pad = renderer.scene.pad
    pose = (pad.x, pad.y, pad.z + 20.0, 0.0, 0.0, 0.3)
    clear = renderer.render(pose, CLEAN, np.random.default_rng(1))
    glare = renderer.render(pose, glares[0], np.random.default_rng(3))
    assert (glare == 255).mean() > (clear == 255).mean() + 0.01  # over-exposed patches


def test_weathers_option_is_checked_and_recorded(tmp_path, capsys):
    with pytest.raises(SystemExit):
        parse_args(["--regime", "far", "--n", "2", "--out", "x", "--weathers", "night,fog"])
    assert "--weathers" in capsys.readouterr().err
    assert parse_args(["--regime", "far", "--n", "2", "--out", "x", "--weathers", "night,rain"]).weathers == (
        "night", "rain")
    out = write_dataset("near", 3, tmp_path / "d", split="val", weathers=("night",))
    assert "weathers: [night]" in (out / "data.yaml").read_text()
    assert {m["weather"] for m in read_manifest(out)} == {"night"}


def test_occlusion_option_covers_each_citys_pad_and_is_checked_and_recorded(tmp_path, capsys):
    for bad in ("0.2,0.7", "-0.1,0.2", "0.3,0.2"):
        with pytest.raises(SystemExit):
            parse_args(["--regime", "near", "--n", "2", "--out", "x", "--occlusion", bad])
        assert "--occlusion" in capsys.readouterr().err
    assert parse_args(["--regime", "near", "--n", "2", "--out", "x", "--occlusion", "0.1,0.3"]).occlusion == [0.1, 0.3]
    first = SPLIT_SEEDS["val"] + 50_000
    covered = SampleSource("near", first, np.random.default_rng(0), CAM, occlusion=(0.2, 0.3))._scene()
    plain = SampleSource("near", first, np.random.default_rng(0), CAM)._scene()
    pad = plain.scene.pad
    assert covered.scene.pad.x == pad.x and covered.scene.occluders and not plain.scene.occluders
    pose = (pad.x, pad.y, pad.z + 15.0, 0.0, 0.0, 0.3)
    u, v, w, h = pad_box(pad, pose, CAM, 0.3)
    inside = (slice(int(v - h / 2), int(v + h / 2)), slice(int(u - w / 2), int(u + w / 2)))
    a = covered.render(pose, CLEAN, np.random.default_rng(1)).astype(int)[inside]
    b = plain.render(pose, CLEAN, np.random.default_rng(1)).astype(int)[inside]
    changed = (np.abs(a - b).sum(-1) > 30).mean()
    assert 0.05 < changed < 0.6, f"{changed:.2f} of the pad's box changed"
    out = write_dataset("near", 3, tmp_path / "occ", split="val", occlusion=(0.2, 0.3))
    assert "occlusion: [0.2, 0.3]" in (out / "data.yaml").read_text()
    assert all(0.2 <= m["occlusion"] <= 0.3 for m in read_manifest(out))
    assert "occlusion" not in read_manifest(write_dataset("near", 2, tmp_path / "plain", split="val"))[0]
