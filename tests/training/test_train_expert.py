"""A tiny training smoke run of ``experiments.training.train_expert``: files, resume, fine-tuning lineage.

Eight rendered frames, 128 px crops, batch 4: seconds on one thread. What is
checked is the plumbing a long run depends on, not accuracy (the shipped
weights' accuracy is tests/test_weights_live.py's and the model card's).
"""
from __future__ import annotations

import pytest
import torch

from detector.expert import load_weights
from experiments.training.make_dataset import SPLIT_SEEDS, write_dataset
from experiments.training.train_expert import parse_args, train

FIRST = SPLIT_SEEDS["train"] + 90_000  # a scene no shipped set uses


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny")
    pads = write_dataset("near", 8, root / "pads", "train", first_scene_seed=FIRST, negative_fraction=0.0)
    hard = write_dataset("near", 4, root / "hard", "train", first_scene_seed=FIRST + 1, negative_fraction=1.0,
                         decoy_share=1.0)
    return root, pads, hard


def _args(root, pads, hard, out, *extra):
    return parse_args(["--expert", "near", "--data", str(pads), str(hard), "--val", str(pads), "--val-n", "4",
                       "--epochs", "1", "--batch", "4", "--crop", "128", "--threads", "1", "--warmup-iters", "1",
                       "--out", str(root / out), *extra])


def test_train_writes_weights_and_checkpoint_and_resume_continues(data):
    root, pads, hard = data
    first = train(_args(root, pads, hard, "a.pt"))
    assert len(first["history"]) == 1 and "val" in first["history"][0]
    _, _, size, meta = load_weights(root / "a.pt")
    assert size == 512 and meta["train_images"] == 12 and meta["epochs"] == 1
    assert meta["data"] == f"{pads} {hard}" and "init" not in meta
    ck = torch.load(root / "a.pt.ckpt", weights_only=False)
    assert ck["epoch"] == 1
    again = train(_args(root, pads, hard, "a.pt", "--epochs", "2", "--resume"))
    assert [h["epoch"] for h in again["history"]] == [1, 2]  # epoch 1 was not trained again
    assert load_weights(root / "a.pt")[3]["epochs"] == 2


def test_fine_tuning_records_what_it_started_from(data):
    root, pads, hard = data
    if not (root / "a.pt").exists():
        train(_args(root, pads, hard, "a.pt"))
    train(_args(root, pads, hard, "b.pt", "--init", str(root / "a.pt")))
    meta = load_weights(root / "b.pt")[3]
    parent = load_weights(root / "a.pt")[3]
    assert meta["init"]["weights"] == str(root / "a.pt")
    assert meta["init"]["epochs"] == parent["epochs"] and meta["init"]["command"] == parent["command"]


def test_a_run_killed_inside_an_epoch_resumes_to_the_uninterrupted_weights(data, monkeypatch):
    """12 images, batch 4: 3 steps per epoch. The killed run saves after every step and dies in epoch 2's
    second step; resumed, it ends with the weights of a run that was never killed (same order, same draws)."""
    from experiments.training import train_expert as te

    root, pads, hard = data
    train(_args(root, pads, hard, "whole.pt", "--epochs", "2"))
    real, calls = te.make_batch, []

    def dies_on_the_fifth_step(*args, **kwargs):
        calls.append(1)
        if len(calls) == 5:
            raise KeyboardInterrupt  # as a kill would, after the save of step 4
        return real(*args, **kwargs)

    monkeypatch.setattr(te, "make_batch", dies_on_the_fifth_step)
    with pytest.raises(KeyboardInterrupt):
        train(_args(root, pads, hard, "killed.pt", "--epochs", "2", "--checkpoint-every-s", "1e-9"))
    ck = torch.load(root / "killed.pt.ckpt", weights_only=False)
    assert ck["epoch"] == 1 and ck["within"]["iter"] == 1 and len(ck["history"]) == 1
    assert not (root / "killed.pt.ckpt.tmp").exists()
    monkeypatch.setattr(te, "make_batch", real)
    resumed = train(_args(root, pads, hard, "killed.pt", "--epochs", "2", "--resume"))
    assert [h["epoch"] for h in resumed["history"]] == [1, 2]
    want, got = load_weights(root / "whole.pt")[0].state_dict(), load_weights(root / "killed.pt")[0].state_dict()
    assert want.keys() == got.keys()
    assert all(torch.equal(want[k], got[k]) for k in want), "the resumed run trained otherwise"


def test_a_run_killed_at_an_epoch_end_resumes_to_the_uninterrupted_weights(data, monkeypatch):
    """The kill falls in epoch 2's first step, before any in-epoch checkpoint: the run resumes from epoch 1's
    end-of-epoch checkpoint, whose random state makes epoch 2 draw what the uninterrupted run drew."""
    from experiments.training import train_expert as te

    root, pads, hard = data
    if not (root / "whole.pt").exists():
        train(_args(root, pads, hard, "whole.pt", "--epochs", "2"))
    real, calls = te.make_batch, []

    def dies_on_the_fourth_step(*args, **kwargs):
        calls.append(1)
        if len(calls) == 4:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(te, "make_batch", dies_on_the_fourth_step)
    with pytest.raises(KeyboardInterrupt):
        train(_args(root, pads, hard, "killed_at_end.pt", "--epochs", "2"))
    ck = torch.load(root / "killed_at_end.pt.ckpt", weights_only=False)
    assert ck["epoch"] == 1 and "within" not in ck and set(ck["random"]) == {"rng", "torch_rng"}
    monkeypatch.setattr(te, "make_batch", real)
    train(_args(root, pads, hard, "killed_at_end.pt", "--epochs", "2", "--resume"))
    want = load_weights(root / "whole.pt")[0].state_dict()
    got = load_weights(root / "killed_at_end.pt")[0].state_dict()
    assert all(torch.equal(want[k], got[k]) for k in want), "the resumed run trained otherwise"
