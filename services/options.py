"""Keep every service README's option table equal to what the code declares.

    python -m services.options            # check: exit 1 naming the READMEs that differ
    python -m services.options --write    # rewrite those tables from the declarations

Each service declares its parameters once, as fields of its config
dataclasses (common.params); its README holds a generated table between
:data:`common.params.BEGIN` and :data:`common.params.END`.
"""
from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from common import params

log = logging.getLogger("options")
ROOT = Path(__file__).resolve().parent


def registry() -> dict[str, tuple[Path, list]]:
    """README and declarations of each service (imported here: this tool is no service)."""
    from services.controller.__main__ import DECLARATIONS as controller
    from services.expert.node import DECLARATIONS as expert
    from services.fusion.__main__ import DECLARATIONS as fusion
    from services.sim.__main__ import DECLARATIONS as sim

    return {"sim": (ROOT / "sim" / "README.md", sim), "expert": (ROOT / "expert" / "README.md", expert),
            "fusion": (ROOT / "fusion" / "README.md", fusion),
            "controller": (ROOT / "controller" / "README.md", controller)}


def stale(write: bool = False) -> list[str]:
    """The services whose README table differs from the code (rewritten when ``write``)."""
    out = []
    for name, (path, decls) in registry().items():
        readme = path.read_text()
        now, want = params.readme_block(readme, decls)
        if now != want:
            out.append(name)
            if write:
                path.write_text(params.write_block(readme, decls))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m services.options", description=__doc__.splitlines()[0])
    p.add_argument("--write", action="store_true", help="rewrite the tables that differ (default: only check)")
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    names = stale(a.write)
    if not names:
        log.info("option tables match the code")
        return 0
    log.info("option tables %s: %s", "rewritten" if a.write else "differ from the code", ", ".join(names))
    return 0 if a.write else 1


if __name__ == "__main__":
    sys.exit(main())
