"""The import layering: services never import each other; the libraries import no service.

Libraries: common, detector, world, recording (and bench/experiments may use anything).
A service is a package under services/; the far and near experts are thin entry points
of the one shared services.expert, and services.options is the README checker over all.
"""
from __future__ import annotations

import ast
from pathlib import Path

from tests.conftest import ROOT

LIBRARIES = ("common", "detector", "world", "recording")
SHARED_BY = {"services.expert": {"far_expert", "near_expert"}}  # an imported service package: who may import it


def imports_of(path: Path) -> set[str]:
    """Every module name ``path`` imports (absolute imports; lazy ones inside functions included)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


def service_of(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if parts[0] == "services" and len(parts) > 1 else None


def test_libraries_import_no_service_and_no_experiment():
    bad = [f"{p.relative_to(ROOT)} imports {m}" for lib in LIBRARIES for p in (ROOT / lib).rglob("*.py")
           for m in imports_of(p) if m.split(".")[0] in ("services", "experiments", "bench")]
    assert not bad, "\n".join(bad)


def test_services_never_import_each_other():
    bad = []
    for pkg in (p for p in (ROOT / "services").iterdir() if (p / "__init__.py").is_file()):
        for path in pkg.rglob("*.py"):
            for m in imports_of(path):
                other = service_of(m)
                if other in (None, pkg.name) or pkg.name in SHARED_BY.get(f"services.{other}", ()):
                    continue
                bad.append(f"{path.relative_to(ROOT)} imports {m}")
    assert not bad, "\n".join(bad)


def test_the_rule_would_catch_a_violation(tmp_path):
    p = tmp_path / "x.py"
    p.write_text("def f():\n    from services.sim.core import SimCore\n")
    assert service_of(next(iter(imports_of(p)))) == "sim"
