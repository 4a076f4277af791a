"""The project's experiments, in three kinds:

- :mod:`experiments.training` — the experts: datasets, training, hard negatives, COCO metrics, live IoU, model card,
  the ONNX export;
- :mod:`experiments.landing` — landings through the real stack: the harness, the paper's trials, one landing,
  replays, rendered descents;
- :mod:`experiments.analysis` — what the trials mean: statistics, the report, figures, video.

Every tool keeps its short command name, ``python -m experiments.<tool>``
(README, Makefile and the issues name them so): :data:`COMMANDS` maps each
name to its module, and :class:`_CommandFinder` makes ``experiments.<tool>``
that module — one object under both names for an import, the module's own
file for ``python -m``.
"""
from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import importlib.util
import sys

COMMANDS = {
    **{name: f"experiments.training.{name}" for name in
       ("make_dataset", "mine_negatives", "train_expert", "eval_detector", "coco", "live_iou", "model_card",
        "export", "calibrate", "train_gate", "pipeline", "compare_detectors")},
    **{name: f"experiments.landing.{name}" for name in
       ("runner", "trials", "land", "replay", "main", "replay_mcap", "render_descent", "benchmark", "chaos",
        "worker", "soak", "control")},
    **{name: f"experiments.analysis.{name}" for name in ("stats", "report", "figures", "video", "worlds", "before_after")},
}


class _CommandLoader(importlib.abc.Loader):
    """Loads ``experiments.<tool>`` as the real module (imports) or runs the real module's code (``-m``)."""

    def __init__(self, target: str):
        self.target = target

    def create_module(self, spec):
        return importlib.import_module(self.target)

    def exec_module(self, module) -> None:
        pass  # the real module is already executed

    def get_code(self, fullname):  # runpy (``python -m experiments.<tool>``) runs this as __main__
        return importlib.util.find_spec(self.target).loader.get_code(self.target)


class _CommandFinder(importlib.abc.MetaPathFinder):
    def find_spec(self, fullname, path=None, target=None):
        prefix, _, name = fullname.partition(".")
        if prefix != "experiments" or name not in COMMANDS:
            return None
        real = importlib.util.find_spec(COMMANDS[name])
        return importlib.machinery.ModuleSpec(fullname, _CommandLoader(COMMANDS[name]), origin=real.origin)


if not any(isinstance(f, _CommandFinder) for f in sys.meta_path):
    sys.meta_path.append(_CommandFinder())
