"""The learned gate: its features, its fit, its model file, and fusion running it."""
from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from common.messages import Detections, Event
from experiments.training import train_gate
from services.fusion.core import Fusion, FusionConfig
from services.fusion.learned import FEATURES, GateModel, features, fit

W = 448.0


def row(u, v, side=20.0, conf=0.8, sigma=2.0, p=-1.0):
    return [u, v, side, side, conf, sigma, p]


def test_features_of_hand_made_boxes():
    boxes = {"far": [row(224, 224, 32, conf=0.6), row(100, 100, 32, conf=0.9)], "near": [row(230, 224, 40, p=0.7)]}
    rows, x = features(boxes, prev=[100, 100, 30, 30], width=W, height=W)
    assert x.shape == (3, len(FEATURES)) and [e for e, _ in rows] == ["far", "far", "near"]
    f = dict(zip(FEATURES, x[1]))  # the far expert's most confident box comes first: the centre one is rank 1
    assert f["rank"] == 1 and f["is_far"] == 1 and f["log_side"] == 0.0 and f["d_centre"] == 0.0
    assert f["other_dist"] == pytest.approx(6 / 40) and f["prev_dist"] == 3.0  # 5.5 sides from the pick: clipped
    near = dict(zip(FEATURES, x[2]))
    assert near["p"] == 0.7 and near["conf"] == 0.8 and near["far_x_size"] == 0.0 and near["rel_sigma"] == 2 / 40
    assert dict(zip(FEATURES, x[0]))["prev_dist"] == 0.0 and f["has_prev"] == 1.0  # the previous pick itself
    _, first = features(boxes, prev=None, width=W, height=W)
    assert {(g["has_prev"], g["prev_dist"]) for g in (dict(zip(FEATURES, r)) for r in first)} == {(0.0, 0.0)}
    _, none = features({}, None, W, W)
    assert none.shape == (0, len(FEATURES))


def _synthetic(rng, n):
    """Frames where the pad is the box both experts agree on; a decoy of the same confidence sits elsewhere."""
    xs, ys = [], []
    for _ in range(n):
        pad = rng.uniform(100, 350, 2)
        decoy = rng.uniform(100, 350, 2)
        boxes = {"far": [row(*pad, conf=rng.uniform(0.5, 1)), row(*decoy, conf=rng.uniform(0.5, 1))],
                 "near": [row(*(pad + rng.normal(0, 1, 2)), conf=rng.uniform(0.5, 1))]}
        rows, x = features(boxes, None, W, W)
        xs.append(x)
        ys += [r[0] == pad[0] or e == "near" for e, r in rows]
    return np.vstack(xs), np.asarray(ys)


def test_the_fit_learns_that_agreement_marks_the_pad():
    rng = np.random.default_rng(0)
    x, y = _synthetic(rng, 300)
    model = fit(x, y)
    xt, yt = _synthetic(rng, 100)
    acc = ((model.prob(xt) >= 0.5) == yt).mean()
    assert acc > 0.95
    assert model.coef[FEATURES.index("other_dist")] < 0  # nearer the other expert's box: more likely the pad


def test_the_model_file_round_trips_and_a_bad_one_is_named(tmp_path):
    model = GateModel(tuple(range(len(FEATURES))), (1.0,) * len(FEATURES), (0.5,) * len(FEATURES), -1.0, 0.6,
                      {"command": "x"})
    path = tmp_path / "gate.json"
    path.write_text(model.to_json())
    assert GateModel.load(path) == model
    d = json.loads(path.read_text())
    for broken, why in ((d | {"features": ["conf"]}, "features"), (d | {"std": [0.0] * len(FEATURES)}, "std > 0"),
                        (d | {"format": "x"}, "not a learned gate model"), (d | {"coef": [1.0]}, "lengths")):
        path.write_text(json.dumps(broken))
        with pytest.raises(ValueError, match=why):
            GateModel.load(path)
    path.write_text("{not json")
    with pytest.raises(ValueError, match="gate.json: not a readable"):
        GateModel.load(path)
    with pytest.raises(ValueError, match="not found"):
        FusionConfig(gate="learned", learned_model=str(tmp_path / "none.json")) and Fusion(
            FusionConfig(gate="learned", learned_model=str(tmp_path / "none.json")))


def _decisive_model(tmp_path):
    """Likes agreement with the other expert, dislikes distance from the centre."""
    coef = [0.0] * len(FEATURES)
    coef[FEATURES.index("other_dist")] = -4.0
    path = tmp_path / "gate.json"
    path.write_text(GateModel((0.0,) * len(FEATURES), (1.0,) * len(FEATURES), tuple(coef), 2.0, 0.5).to_json())
    return path


def test_fusion_runs_the_learned_gate_on_every_box(tmp_path):
    core = Fusion(FusionConfig(gate="learned", smoothing="none", learned_model=str(_decisive_model(tmp_path))))
    core.set_expected(["far", "near"])
    core.on_event(Event(kind="reset", trial="t"))
    far = [[224.0, 224.0, 20.0, 20.0, 0.95], [320.0, 100.0, 20.0, 20.0, 0.6]]  # a decoy at the centre, the pad off
    core.on_detections(Detections(seq=0, trial="t", expert="far", boxes=far, sigma_px=[2.0, 2.0]), 0.0)
    (target,) = core.on_detections(Detections(seq=0, trial="t", expert="near",
                                              boxes=[[321.0, 101.0, 22.0, 22.0, 0.7]]), 0.0)
    assert target.valid and target.raw_box[:2] != [224.0, 224.0]  # not the paper's decoy
    core.on_detections(Detections(seq=1, trial="t", expert="far", boxes=[[224.0, 224.0, 20.0, 20.0, 0.9]]), 0.0)
    (target,) = core.on_detections(Detections(seq=1, trial="t", expert="near", boxes=[]), 0.0)
    assert not target.valid  # alone and far from any agreement: under min_p


def _diagnosis(tmp_path, n_trials=8, frames=30, seed=0):
    rng = np.random.default_rng(seed)
    d = tmp_path / "flights"
    (d / "diagnosis").mkdir(parents=True)
    for k in range(n_trials):
        per_frame = []
        for s in range(frames):
            pad = [float(v) for v in rng.uniform(260, 330, 2)] + [30.0, 30.0]  # never under the decoy
            decoy = [224.0 + rng.normal(0, 3), 224.0 + rng.normal(0, 3), 30.0, 30.0]
            far = [decoy + [0.9, 2.0, 0.9], pad + [0.8, 2.0, 0.8]]
            near = [[pad[0] + 1, pad[1], 30.0, 30.0, 0.7, 3.0, 0.7]]
            per_frame.append([s, pad, "far", decoy, far, near])  # the paper's gate took the decoy at the centre
        (d / "diagnosis" / f"dual_{k:03d}.json").write_text(json.dumps({"experts": ["far", "near"],
                                                                       "per_frame": per_frame}))
    return d


def test_train_gate_learns_from_recorded_flights_and_beats_the_flown_gate(tmp_path, capsys):
    out = tmp_path / "gate.json"
    info = train_gate.main(["--flights", str(_diagnosis(tmp_path)), "--out", str(out)])
    held = info["held_out"]
    assert held["flown_hit"] == 0.0 and held["oracle_hit"] == 1.0 and held["learned_hit"] > 0.95
    model = GateModel.load(out)
    assert model.info["trials"] == 8 and model.info["held_out_trials"] == 2
    assert "--flights" in model.info["command"]
    assert "learned_hit=" in capsys.readouterr().out


def test_train_gate_refuses_flights_without_diagnosis(tmp_path):
    with pytest.raises(SystemExit, match="no diagnosis"):
        train_gate.main(["--flights", str(tmp_path), "--out", str(tmp_path / "g.json")])


def _interaction(rng, n):
    """Boxes on the pad exactly when the expert is in its own regime: far boxes small, near boxes large (a sign
    flip of log_side with is_far, left out of the features as far_x_size would give it away)."""
    x = np.zeros((n, len(FEATURES)))
    x[:, FEATURES.index("is_far")] = rng.integers(0, 2, n)
    x[:, FEATURES.index("log_side")] = rng.uniform(-2, 2, n)
    x[:, FEATURES.index("conf")] = rng.uniform(0.5, 1, n)
    y = (x[:, 0] == 1) == (x[:, FEATURES.index("log_side")] < 0)
    return x, y


def test_the_mlp_learns_an_interaction_the_logistic_regression_cannot():
    rng = np.random.default_rng(1)
    x, y = _interaction(rng, 600)
    xt, yt = _interaction(rng, 300)
    linear, mlp = fit(x, y), fit(x, y, l2=0.1, hidden=6)
    def acc(m):
        return ((m.prob(xt) >= 0.5) == yt).mean()

    assert acc(linear) < 0.7 < 0.95 < acc(mlp)
    assert mlp.kind == "MLP (6 tanh units)" and linear.kind == "logistic regression"
    assert fit(x, y, l2=0.1, hidden=6) == mlp  # seeded: the same data give the same model


def test_an_mlp_file_round_trips_and_a_logistic_file_still_loads(tmp_path):
    rng = np.random.default_rng(2)
    x, y = _interaction(rng, 200)
    mlp = replace(fit(x, y, hidden=3), info={"command": "x"})
    path = tmp_path / "gate.json"
    path.write_text(mlp.to_json())
    assert json.loads(path.read_text())["version"] == 2 and GateModel.load(path) == mlp
    d = json.loads(path.read_text())
    for broken in (d | {"hidden": {"w": d["hidden"]["w"][:-1], "b": d["hidden"]["b"]}},
                   d | {"coef": d["coef"] + [1.0]}, d | {"hidden": {"w": d["hidden"]["w"], "b": [float("nan")] * 3}}):
        path.write_text(json.dumps(broken))
        with pytest.raises(ValueError, match="malformed"):
            GateModel.load(path)
    path.write_text(json.dumps(d | {"version": 1}))  # a version 1 file never has a hidden layer: it is logistic
    with pytest.raises(ValueError, match="lengths"):
        GateModel.load(path)
    linear = replace(fit(x, y), info={"command": "x"})
    path.write_text(linear.to_json())
    assert json.loads(path.read_text())["version"] == 1 and "hidden" not in json.loads(path.read_text())
    assert GateModel.load(path) == linear


def test_train_gate_fits_an_mlp_when_asked(tmp_path):
    out = tmp_path / "gate.json"
    info = train_gate.main(["--flights", str(_diagnosis(tmp_path)), "--out", str(out), "--hidden", "4"])
    assert info["held_out"]["learned_hit"] > 0.95 and len(GateModel.load(out).hidden_b) == 4
    assert "--hidden 4" in info["command"]
