"""A missing optional dependency skips a test locally but fails it in CI, and no test skips any other way."""

import os
import re
import subprocess
import sys

from conftest import ROOT

PROBE = """
from conftest import require_module

def test_needs_a_missing_module():
    require_module("a_module_that_is_not_installed")
"""


# pytest as from a checkout that is not pip-installed, as the README allows: the editable install's import hook
# taken out, so the scripts import from the checkout, through PYTHONPATH, or not at all.
AS_FROM_A_CHECKOUT = """
import sys
sys.meta_path[:] = [finder for finder in sys.meta_path if "__editable__" not in repr(finder)]
import pytest
sys.exit(pytest.main(sys.argv[1:]))
"""


def test_a_missing_dependency_fails_in_ci_and_skips_elsewhere(tmp_path):
    """The probe runs from a checkout: PYTHONPATH holds tests/ (conftest) and the repository root (the scripts
    conftest imports), whether or not the project is pip-installed."""
    (tmp_path / "test_probe.py").write_text(PROBE)
    results = {}
    for ci in ("true", ""):
        env = {**os.environ, "CI": ci, "PYTHONPATH": os.pathsep.join([os.path.join(ROOT, "tests"), ROOT])}
        cmd = [sys.executable, "-c", AS_FROM_A_CHECKOUT, "-q", "-p", "no:cacheprovider", str(tmp_path)]
        out = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path, env=env)
        results[ci] = (out.returncode, out.stdout.strip().splitlines()[-1])
    assert results["true"][0] == 1 and "1 failed" in results["true"][1], results
    assert results[""][0] == 0 and "1 skipped" in results[""][1], results


def test_no_test_skips_but_through_conftest():
    """pytest.skip, importorskip and skipif outside conftest.missing would skip in CI too."""
    tests = os.path.join(ROOT, "tests")
    for name in sorted(os.listdir(tests)):
        if name.endswith(".py") and name != "conftest.py":
            text = open(os.path.join(tests, name)).read()
            found = re.findall(r"pytest\.(?:skip|importorskip|mark\.skip|mark\.skipif|mark\.xfail)\b", text)
            assert name == "test_ci.py" or not found, f"{name}: {found}; use conftest.missing / require_module"


def readme_block_after(heading: str) -> str:
    """The first bash block below a README.md heading."""
    readme = open(os.path.join(ROOT, "README.md")).read()
    section = readme.split(f"\n{heading}\n", 1)[1]
    return section.split("```bash\n", 1)[1].split("```", 1)[0].strip()


def test_ci_runs_the_readmes_setup_and_test_command_as_written():
    """.ci/run makes the quick start's virtual environment with python3 and runs the README's test command, the one
    line of its Tests section, character for character; the quick start's command creates and activates that
    environment before anything is installed, and ends by training."""
    ci = open(os.path.join(ROOT, ".ci", "run")).read()
    test_command = readme_block_after("## Tests")
    assert "\n" not in test_command and test_command.endswith("python -m pytest -q")
    assert f"\n{test_command}\n" in ci
    quick_start = readme_block_after("## Quick start").replace("\\\n", " ")
    steps = [step.strip() for step in quick_start.split("&&")]
    assert steps[:2] == ["python3 -m venv .venv", ". .venv/bin/activate"], steps
    assert "python3 -m venv .venv" in ci and ". .venv/bin/activate" in ci
    assert steps[-1].startswith("python ppo_discrete.py --env CartPole-v1")
    assert any(step.startswith("pip install torch") and "whl/cpu" in step for step in steps)
