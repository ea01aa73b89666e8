"""README.md as a front door: its results table is what the committed suites measured, its picture is the one
`benchmark/run.py --grid` draws, its links and pitfall citations resolve, and it stays short.

The results table's rows are matched by env id (and `--env-kwargs`, where given) to the experiments of run.py's
GRID_SUITES (`defaults`, `mujoco`): a suite that gains an env needs a row, and a rerun that moves a figure needs
the README to follow."""

import glob
import importlib.util
import json
import os
import re

import numpy as np
import pytest

from conftest import ROOT, require_module

spec = importlib.util.spec_from_file_location("bench_run_readme", os.path.join(ROOT, "benchmark", "run.py"))
bench = importlib.util.module_from_spec(spec)
spec.loader.exec_module(bench)

RESULTS_HEADER = "| env | seeds | our defaults |"
# "-75.7 ± 0.5 at 500k": mean ± std over seeds of the last-100-episode mean, at a budget of --total-timesteps.
FINAL = re.compile(r"(-?[\d,]+(?:\.\d+)?) ± ([\d,]+(?:\.\d+)?) at (\d+)(k|M)")
# "10/10 reach R20 500, median 27,500 steps (worst 41,176)": runs stopped by --target-return.
SOLVED = re.compile(r"(\d+)/(\d+) reach R20 (-?[\d,.]+), median ([\d,]+) steps \(worst ([\d,]+)\)")


def read(path: str) -> str:
    with open(os.path.join(ROOT, path)) as f:
        return f.read()


def number(text: str) -> tuple[float, int]:
    """A figure as the table shows it: its value and its number of decimals."""
    decimals = len(text.split(".")[1]) if "." in text else 0
    return float(text.replace(",", "")), decimals


def assert_shown(text: str, actual: float, what: str) -> None:
    value, decimals = number(text)
    assert abs(value - actual) <= 0.5 * 10**-decimals + 1e-9, f"README says {what} {text}, the runs give {actual}"


def results_table(readme: str) -> list[list[str]]:
    table = readme.split(RESULTS_HEADER, 1)[1].split("\n\n", 1)[0]
    return [[c.strip() for c in row.strip().strip("|").split("|")] for row in table.strip().splitlines()[2:]]


def row_label(exp: dict) -> str:
    """The env cell of an experiment's row: its env id, and its `--env-kwargs` where it has any."""
    kwargs = re.search(r"--env-kwargs ((?:(?!--)\S+ ?)+)", exp["flags"])
    return exp["env"] + (f" `--env-kwargs {kwargs.group(1).strip()}`" if kwargs else "")


def committed_experiments(results: str) -> dict[str, dict]:
    """Row label -> its experiment's entry in `<suite>/results.json`, for every suite the README's table covers."""
    found = {}
    for suite_name in bench.GRID_SUITES:
        with open(os.path.join(results, suite_name, "results.json")) as f:
            for exp in json.load(f).values():
                found.setdefault(row_label(exp), exp)
    return found


def flag_value(flags: str, name: str) -> str | None:
    match = re.search(rf"{name} (\S+)", flags)
    return match.group(1) if match else None


def check_results_table(readme: str, results: str) -> None:
    """Every figure of ours in README.md's results table, against the committed results.json files."""
    experiments = committed_experiments(results)
    rows = results_table(readme)
    assert sorted(r[0] for r in rows) == sorted(experiments), "README's results table: one row per suite env"
    for env, seeds, ours, *_ in rows:
        runs, flags = experiments[env]["runs"], experiments[env]["flags"]
        assert int(seeds) == len(runs), f"README: {env} on {seeds} seeds, results.json has {len(runs)} runs"
        if match := SOLVED.fullmatch(ours):
            solved, total, target, median, worst = match.groups()
            steps = np.array([r["steps_to_target"] for r in runs])
            reached = steps[~np.isnan(steps)]
            assert (int(solved), int(total)) == (len(reached), len(runs)), f"README: {env} {solved}/{total}"
            assert float(flag_value(flags, "--target-return")) == float(target), f"README: {env} target {target}"
            assert_shown(median, float(np.median(reached)), f"{env} median steps")
            assert_shown(worst, float(reached.max()), f"{env} worst steps")
        elif match := FINAL.fullmatch(ours):
            mean, std, budget, unit = match.groups()
            final = [r["final_return_100"] for r in runs]
            assert_shown(mean, float(np.mean(final)), f"{env} mean")
            assert_shown(std, float(np.std(final)), f"{env} std")
            steps = int(budget) * (1000 if unit == "k" else 1_000_000)
            assert int(flag_value(flags, "--total-timesteps")) == steps, f"README: {env} at {budget}{unit}"
        else:
            pytest.fail(f"README: {env}'s cell {ours!r} is in neither form this test reads")


def test_readme_results_table_matches_the_committed_runs():
    check_results_table(read("README.md"), bench.RESULTS)


def test_a_figure_that_differs_from_the_runs_turns_the_check_red():
    """The check itself, on copies of the README with one figure changed in the last digit shown."""
    readme = read("README.md")
    rows = results_table(readme)
    for old, new in (
        (rows[0][2], rows[0][2].replace("median 27,500", "median 27,600")),
        (rows[1][2], "-75.8 ± 0.5 at 500k"),
    ):
        assert old != new and old in readme
        with pytest.raises(AssertionError):
            check_results_table(readme.replace(old, new, 1), bench.RESULTS)


def test_readme_front_door():
    """Short, with the results table and the picture on its first screen, and no project history."""
    readme = read("README.md")
    lines = readme.splitlines()
    assert len(lines) <= 220, len(lines)
    first = "\n".join(lines[:60])
    assert RESULTS_HEADER in first and f"](benchmark/results/{bench.GRID_FILE})" in first
    assert "python -m pytest -q\n" in readme  # the test command .ci/run runs
    assert "python -m pytest -q" in read(".ci/run")
    for word in ("round", "pre-issue", "issue ("):
        assert word not in readme.lower(), word
    hashes = re.findall(r"\b(?=[0-9a-f]*[a-f])(?=[0-9a-f]*\d)[0-9a-f]{7,40}\b", readme)
    assert not hashes, hashes


def test_readme_picture_is_committed_and_small():
    path = os.path.join(bench.RESULTS, bench.GRID_FILE)
    assert os.path.getsize(path) < 300_000


def write_run(out_dir: str, name: str, seed: int, returns: list[float]) -> None:
    os.makedirs(os.path.join(out_dir, "episodes"), exist_ok=True)
    stem = os.path.join(out_dir, "episodes", f"{name}__{seed}")
    with open(stem + ".csv", "w") as f:
        f.write("global_step,env_index,return,length,terminated,truncated\n")
        f.writelines(f"{100 * (i + 1)},0,{r},100,1,0\n" for i, r in enumerate(returns))
    with open(stem + ".json", "w") as f:
        json.dump({"command": "", "wall_s": 1.0, "summary": ""}, f)


def test_grid_is_drawn_from_the_saved_csvs(tmp_path):
    """`run.py --grid`'s function on hand-made CSVs: one panel per env with runs (none for a run with
    `--env-kwargs`), written to results/GRID_FILE."""
    require_module("matplotlib")
    for seed in (11, 12):
        write_run(str(tmp_path / "defaults"), "cartpole", seed, [10.0 * seed + i for i in range(30)])
    write_run(str(tmp_path / "mujoco"), "hopper", 1, [float(i) for i in range(25)])
    write_run(str(tmp_path / "mujoco"), "ant_nocfrc", 101, [float(i) for i in range(25)])  # has --env-kwargs
    assert [s["env"] for s, _ in bench.grid_panels(str(tmp_path))] == ["CartPole-v1", "Hopper-v5"]
    path = bench.plot_defaults_grid(str(tmp_path))
    assert path == str(tmp_path / bench.GRID_FILE) and os.path.getsize(path) > 1000


def slug(heading: str) -> str:
    """GitHub's anchor for a Markdown heading."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return text.replace(" ", "-")


def anchors(path: str) -> set[str]:
    text = re.sub(r"^```.*?^```", "", read(path), flags=re.M | re.S)  # a `# comment` in a code block is no heading
    found = {slug(h) for h in re.findall(r"^#+ (.+)$", text, re.M)}
    return found | set(re.findall(r'<a id="([^"]+)"></a>', text))


DOCS = ["README.md", "benchmark/README.md", "tests/README.md"]
DOCS += sorted(os.path.relpath(p, ROOT) for p in glob.glob(os.path.join(ROOT, "benchmark", "results", "*", "NOTES.md")))


@pytest.mark.parametrize("doc", DOCS)
def test_local_links_resolve(doc):
    """Every relative link of the READMEs names a file of the checkout, and its #anchor a heading there."""
    base = os.path.dirname(doc)
    for target in re.findall(r"\]\(([^)\s]+)\)", read(doc)):
        if re.match(r"[a-z]+:", target):
            continue
        path, _, anchor = target.partition("#")
        path = os.path.normpath(os.path.join(base, path)) if path else doc
        assert os.path.exists(os.path.join(ROOT, path)), f"{doc}: {target}"
        if anchor and path.endswith(".md"):  # the scripts' #L<line> links: test_cli.py's map test
            assert anchor in anchors(path), f"{doc}: {target}"


def pitfall_rows() -> dict[int, str]:
    """tests/README.md's numbered list: number -> its row."""
    rows = re.findall(r'^\| <a id="pitfall-(\d+)"></a>\1 \|(.+)$', read("tests/README.md"), re.M)
    return {int(n): row for n, row in rows}


def test_every_pitfall_citation_resolves_to_the_list():
    """The list is numbered 1..N with a test named in each row that exists in tests/; every pitfall number
    cited in the scripts, the tests, the benchmarks and the READMEs is one of its rows."""
    rows = pitfall_rows()
    assert sorted(rows) == list(range(1, len(rows) + 1)) and len(rows) >= 13
    sources = glob.glob(os.path.join(ROOT, "tests", "*.py")) + glob.glob(os.path.join(ROOT, "benchmark", "*.py"))
    sources = {p: open(p).read() for p in sources + glob.glob(os.path.join(ROOT, "ppo_*.py"))}
    defined = set(re.findall(r"^def (test_\w+)", "\n".join(sources.values()), re.M))
    for n, row in rows.items():
        named = re.findall(r"`(test_\w+)`", row)
        assert named and set(named) <= defined, f"pitfall {n}: {set(named) - defined or 'no test named'}"
    sources.update({p: read(p) for p in ("README.md", "benchmark/README.md", "tests/README.md")})
    cited = re.compile(r"\b(?:PITFALLS|[Pp]itfalls?) (\d+)\b")
    for path, text in sources.items():
        for n in cited.findall(text):
            assert int(n) in rows, f"{os.path.relpath(path, ROOT)} cites pitfall {n}, which tests/README.md lacks"
