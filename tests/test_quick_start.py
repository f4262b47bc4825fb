"""The README's quick start is what CI runs: its test command appears verbatim in .ci/run."""

import re

from tests.conftest import REPO_ROOT


def _quick_start_commands() -> list[str]:
    readme = (REPO_ROOT / "README.md").read_text(encoding="utf-8")
    block = re.search(r"## Quick start\n+```bash\n(.*?)```", readme, re.S)
    assert block, "README has no bash block under '## Quick start'"
    return [line for line in block.group(1).splitlines()
            if line.strip() and not line.lstrip().startswith("#")]


def test_the_quick_start_is_two_commands_one_running_the_paper_scenario_one_the_tests():
    run, test = _quick_start_commands()
    assert run.startswith("python3 -m venv .venv") and run.endswith("overtake run")
    assert test.startswith("python3 -m venv .venv") and test.endswith("pytest -q")


def test_ci_runs_the_readmes_test_command_verbatim():
    _, test = _quick_start_commands()
    ci = (REPO_ROOT / ".ci" / "run").read_text(encoding="utf-8").splitlines()
    assert test in ci
