"""README.md as a front door: its results table is what the committed suites measured, its picture is the one
`benchmark/run.py --grid` draws, its links and pitfall citations resolve, and it stays short.

The results table's rows are matched by env id (and `--env-kwargs`, where given) to the experiments of run.py's
GRID_SUITES (`defaults`, `mujoco`): a suite that gains an env needs a row, and a rerun that moves a figure needs
the README to follow."""

import glob
import importlib.util
import json
import math
import os
import re

import numpy as np
import pytest

from conftest import ROOT, require_module

spec = importlib.util.spec_from_file_location("bench_run_readme", os.path.join(ROOT, "benchmark", "run.py"))
bench = importlib.util.module_from_spec(spec)
spec.loader.exec_module(bench)

RESULTS_HEADER = bench.README_HEADER
# "-75.7 ± 0.5": mean ± std over seeds of the last-100-episode mean, or of the deterministic evaluation's mean;
# one seed's value stands alone.
FINAL = re.compile(r"(-?[\d,]+(?:\.\d+)?)(?: ± ([\d,]+(?:\.\d+)?))?")
# "10/10, median 27,500 steps (worst 41,176)": runs stopped by --target-return.
SOLVED = re.compile(r"(\d+)/(\d+), median ([\d,]+) steps \(worst ([\d,]+)\)")
BUDGET = re.compile(r"R20 (-?[\d.]+)|(\d+)(k|M)")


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
    rows = [row for row in table.strip().splitlines() if not row.startswith("|---")]
    return [[c.strip() for c in row.strip().strip("|").split("|")] for row in rows]


def row_label(exp: dict) -> str:
    """The env cell of an experiment's row: its env id, and its `--env-kwargs` where it has any."""
    kwargs = re.search(r"--env-kwargs ((?:(?!--)\S+ ?)+)", exp["flags"])
    return exp["env"] + (f" `--env-kwargs {kwargs.group(1).strip()}`" if kwargs else "")


def committed_experiments(results: str) -> dict[str, tuple[dict, dict | None]]:
    """Row label -> (our experiment's entry in `<suite>/results.json`, the peers suite's entry of the same name, or
    None), for every suite the README's table covers."""
    with open(os.path.join(results, bench.PEERS, "results.json")) as f:
        peers = json.load(f)
    found = {}
    for suite_name in bench.GRID_SUITES:
        with open(os.path.join(results, suite_name, "results.json")) as f:
            for name, exp in json.load(f).items():
                peer = None if "--env-kwargs" in exp["flags"] else peers.get(name)
                found.setdefault(row_label(exp), (exp, peer))
    return found


def flag_value(flags: str, name: str) -> str | None:
    match = re.search(rf"{name} (\S+)", flags)
    return match.group(1) if match else None


def check_training_cell(cell: str, exp: dict | None, what: str) -> None:
    """A training cell against its experiment's runs: the target form, mean ± std, or a dash for no runs."""
    if exp is None:
        assert cell == bench.MISSING, f"README: {what} shows {cell!r} for runs that are not there"
        return
    runs = exp["runs"]
    if match := SOLVED.fullmatch(cell):
        solved, total, median, worst = match.groups()
        steps = np.array([r["steps_to_target"] for r in runs])
        reached = steps[~np.isnan(steps)]
        assert (int(solved), int(total)) == (len(reached), len(runs)), f"README: {what} {solved}/{total}"
        assert_shown(median, float(np.median(reached)), f"{what} median steps")
        assert_shown(worst, float(reached.max()), f"{what} worst steps")
    elif match := FINAL.fullmatch(cell):
        check_mean_std(match, [r["final_return_100"] for r in runs], what)
    else:
        pytest.fail(f"README: {what}'s cell {cell!r} is in neither form this test reads")


def check_eval_cell(cell: str, exp: dict | None, what: str) -> None:
    """An evaluation cell: the mean ± std of the runs' deterministic evaluations, or a dash where none has one."""
    values = [r.get("eval_return", math.nan) for r in exp["runs"]] if exp is not None else []
    values = [v for v in values if not math.isnan(v)]
    if not values:
        assert cell == bench.MISSING, f"README: {what} shows {cell!r} for evaluations that are not there"
        return
    match = FINAL.match(cell)
    assert match, f"README: {what}'s cell {cell!r}"
    check_mean_std(match, values, what)


def check_mean_std(match: re.Match, values: list[float], what: str) -> None:
    """A FINAL cell against its values: their mean, and their std unless there is one value, shown alone."""
    assert_shown(match.group(1), float(np.mean(values)), f"{what} mean")
    assert (match.group(2) is None) == (len(values) == 1), f"README: {what} shows a std for {len(values)} value(s)"
    if match.group(2) is not None:
        assert_shown(match.group(2), float(np.std(values)), f"{what} std")


def check_results_table(readme: str, results: str) -> None:
    """Every figure of README.md's results table, ours and the peer's, against the committed results.json files,
    and the table as a whole against what `run.py --readme` writes from them."""
    experiments = committed_experiments(results)
    rows = results_table(readme)
    assert sorted(r[0] for r in rows) == sorted(experiments), "README's results table: one row per suite env"
    for env, budget, seeds, ours, ours_eval, peer_training, peer_eval, *_ in rows:  # speed cells: the table check below
        exp, peer = experiments[env]
        n_peer = len(peer["runs"]) if peer else 0
        assert seeds == f"{len(exp['runs'])} / {n_peer}", f"README: {env} seeds {seeds}"
        for side in (exp, peer):
            if side is None:
                continue
            match = BUDGET.fullmatch(budget)
            assert match, f"README: {env} budget {budget!r}"
            target, amount, unit = match.groups()
            if target is not None:
                assert float(flag_value(side["flags"], "--target-return")) == float(target), f"README: {env} target"
            else:
                steps = int(amount) * (1000 if unit == "k" else 1_000_000)
                assert int(flag_value(side["flags"], "--total-timesteps")) == steps, f"README: {env} at {budget}"
        check_training_cell(ours, exp, f"{env} ours")
        check_eval_cell(ours_eval, exp, f"{env} ours, eval")
        check_training_cell(peer_training, peer, f"{env} SB3")
        check_eval_cell(peer_eval, peer, f"{env} SB3, eval")
    table = readme.split(RESULTS_HEADER, 1)[1].split("\n\n", 1)[0]
    assert RESULTS_HEADER + table + "\n" == bench.readme_table(results), "README: rerun `benchmark/run.py --readme`"


def test_readme_results_table_matches_the_committed_runs():
    check_results_table(read("README.md"), bench.RESULTS)


def bump_last_digit(cell: str, after: str = "") -> str:
    """`cell` with the last digit of the first number after `after` changed: 28,212 -> 28,213, -75.2 -> -75.3."""
    start = cell.index(after) + len(after)
    number = re.compile(r"\d[\d,]*(\.\d+)?").search(cell, start)
    last = number.end() - 1
    return cell[:last] + str((int(cell[last]) + 1) % 10) + cell[last + 1 :]


def test_a_figure_that_differs_from_the_runs_turns_the_check_red():
    """The check itself, on copies of the README with one figure changed in the last digit shown."""
    readme = read("README.md")
    rows = results_table(readme)
    for old, new in (
        (rows[0][3], bump_last_digit(rows[0][3], "median ")),
        (rows[1][3], bump_last_digit(rows[1][3])),
        (rows[1][2], "5 / 1"),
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
