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


def test_a_missing_dependency_fails_in_ci_and_skips_elsewhere(tmp_path):
    (tmp_path / "test_probe.py").write_text(PROBE)
    results = {}
    for ci in ("true", ""):
        env = {**os.environ, "CI": ci, "PYTHONPATH": os.path.join(ROOT, "tests")}
        out = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(tmp_path)],
                             capture_output=True, text=True, cwd=tmp_path, env=env)  # fmt: skip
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
