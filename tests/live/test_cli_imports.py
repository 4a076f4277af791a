"""Light command lines reject bad values in a fresh process without loading torch or opening a session.

The in-process cases of every command line are tests/unit/test_cli_errors.py; these two start a Python
process each, so that nothing imported earlier in the test run can hide an import.
"""
from __future__ import annotations

import re
import subprocess
import sys

from tests.unit.test_cli_errors import LIGHT, REQUIRED, ROOT


def test_light_command_lines_reject_before_importing_torch():
    """Importing these parsers and failing in each loads neither torch nor a session."""
    code = "\n".join([
        "import importlib, sys",
        "import zenoh",
        "zenoh.open = lambda *a, **k: sys.exit('a session was opened')",
        f"for name, (module, argv) in {dict((n, (m, REQUIRED.get(n, []) + ['--nonexistent-option'])) for n, m in LIGHT.items())!r}.items():",
        "    try:",
        "        importlib.import_module(module).parse_args(argv)",
        "    except SystemExit as e:",
        "        assert e.code == 2, (name, e.code)",
        "    else:",
        "        raise AssertionError(name)",
        "print('torch loaded:', 'torch' in sys.modules)",
    ])
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "torch loaded: False" in r.stdout, r.stdout


def test_an_expert_rejects_a_bad_value_before_importing_torch():
    """The whole process: ``python -m services.far_expert --conf nan`` exits 2 without loading torch."""
    r = subprocess.run([sys.executable, "-X", "importtime", "-m", "services.far_expert", "--conf", "nan"],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    errors = [ln for ln in r.stderr.splitlines() if "error:" in ln]
    assert errors and "--conf" in errors[-1] and "nan" in errors[-1], r.stderr[-2000:]
    imported = [ln for ln in r.stderr.splitlines() if ln.startswith("import time:")]
    assert imported, "no -X importtime output"
    assert not [ln for ln in imported if re.search(r"\|\s+torch(\.|$)", ln)], "torch imported before the error"
