"""bench.messages runs and ends with its summary line; a bad --repeats is refused."""
from __future__ import annotations

import re

import pytest

from bench import messages


def test_the_benchmark_ends_with_its_line(capsys):
    assert messages.main(["--repeats", "1"]) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert re.fullmatch(r"frame_decode_us=[\d.]+ detections_decode_us=[\d.]+ msgspec_frame_decode_us=([\d.]+|na) "
                        r"msgspec_detections_decode_us=([\d.]+|na)", last), last


def test_a_bad_repeat_count_is_one_line(capsys):
    with pytest.raises(SystemExit) as e:
        messages.main(["--repeats", "0"])
    assert e.value.code == 2 and "--repeats" in capsys.readouterr().err
