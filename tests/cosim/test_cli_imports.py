"""The CLI's parser is built by every command, so it must not import what only some commands
need: `overtake run` without --plot loads neither the studies nor the figures."""

import os
import subprocess
import sys
from pathlib import Path

from cosim.cli import _parser
from cosim.studies.compare import VARIANT_NAMES

REPO = Path(__file__).resolve().parents[2]


def test_parser_imports_no_studies_or_figures() -> None:
    code = ("import sys; from cosim.cli import _parser; _parser(); "
            "print(','.join(sorted(m for m in sys.modules "
            "if m.startswith(('cosim.studies', 'cosim.figures', 'matplotlib', 'dask')))))")
    env = dict(os.environ, PYTHONPATH=str(REPO))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, env=env, cwd=REPO)
    assert out.stdout.strip() == ""


def test_compare_help_lists_every_variant() -> None:
    sub = next(a for a in _parser()._subparsers._group_actions  # type: ignore[union-attr]
               if a.choices and "compare" in a.choices).choices["compare"]
    text = " ".join(sub.format_help().split())  # the help wraps lines
    names = ", ".join(VARIANT_NAMES)
    assert f"all of {names})" in text
