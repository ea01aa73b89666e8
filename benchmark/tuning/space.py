"""The search space: the grammar of --space (`flag=kind:args`), the scripts' default spaces, an --enqueue flag
set as Optuna's values, and the scripts' own flags and defaults, read from their Args dataclasses."""

import decimal
import json
import math
import shlex
import subprocess
import sys
from dataclasses import dataclass

from .common import ROOT, fail, run_env, say

KINDS = ("float", "loguniform", "log1m", "int", "choice", "bool")
# Flags tune.py sets itself on every run; --space and --fixed may not name them.
OWN_FLAGS = {"env", "seed", "total-timesteps", "eval-episodes", "log-dir", "target-return"}

# The default search spaces, one `flag=kind:args` per searched flag (the grammar of --space):
#   float:LO:HI, loguniform:LO:HI, int:LO:HI (both ends included), choice:A,B,C (each choice may hold several
#   words, "64 64"), bool (--flag or --no-flag), log1m:LO:HI (HI < 1: 1 - value is log-uniform, for discounts:
#   0.99 to 0.999 is as wide as 0.9 to 0.99; Optuna's parameter is named 1-<flag> and holds 1 - value).
#   `hidden-width=...` stands for `--hidden-sizes W W`.
# Each comment starts with the script's default, which the space holds (tests/test_tune.py checks both). The
# rollout shapes are powers of two from 512 transitions up, so every num-minibatches choice divides them, and
# minibatches hold 16 rows or more (checked too).
DEFAULT_SPACES = {
    "ppo_discrete.py": [
        "learning-rate=loguniform:1e-4:1e-2",  # 1.5e-3
        "num-envs=choice:4,8,16",  # 8
        "num-steps=choice:128,256,512",  # 128
        "update-epochs=int:2:12",  # 8
        "num-minibatches=choice:1,2,4,8,16,32",  # 32
        "gamma=log1m:0.98:0.9995",  # 0.999
        "gae-lambda=float:0.8:1.0",  # 0.97
        "clip-coef=float:0.1:0.4",  # 0.2
        "ent-coef=loguniform:1e-5:0.05",  # 0.02 (annealed to 0 by --anneal-ent, the default)
        "vf-coef=float:0.25:1.0",  # 0.5
        "hidden-width=choice:32,64,128,256",  # 64 64
    ],
    "ppo_continuous.py": [
        "learning-rate=loguniform:1e-4:5e-3",  # 3e-4
        "num-envs=choice:1,4,8,16",  # 1
        "num-steps=choice:512,1024,2048",  # 2048
        "update-epochs=int:2:12",  # 5
        "num-minibatches=choice:1,2,4,8,16,32",  # 32
        "gamma=log1m:0.98:0.9995",  # 0.995
        "gae-lambda=float:0.8:1.0",  # 0.9
        "clip-coef=float:0.1:0.4",  # 0.2
        "ent-coef=loguniform:1e-6:1e-2",  # 0 (a log scale cannot hold 0: its low end, 1e-6, is as good as none)
        "vf-coef=float:0.25:1.0",  # 0.5
        "hidden-width=choice:64,128,256",  # 256 256
        "norm-obs=bool",  # on
        "norm-reward=bool",  # on
        "init-log-std=float:-2.0:0.5",  # -0.5
    ],
}


@dataclass(frozen=True)
class Param:
    """One searched flag. `args`: (low, high) for float, loguniform, log1m and int; the choices for choice; () for
    bool."""

    name: str
    kind: str
    args: tuple

    @property
    def key(self) -> str:
        """Optuna's name for it: a log1m parameter holds 1 - the flag's value, and its name says so."""
        return f"1-{self.name}" if self.kind == "log1m" else self.name

    def suggest(self, trial):
        if self.kind in ("float", "loguniform"):
            return trial.suggest_float(self.name, *self.args, log=self.kind == "loguniform")
        if self.kind == "log1m":
            low, high = self.args
            return trial.suggest_float(self.key, one_minus(high), one_minus(low), log=True)
        if self.kind == "int":
            return trial.suggest_int(self.name, *self.args)
        if self.kind == "bool":
            return trial.suggest_categorical(self.name, [True, False])
        return trial.suggest_categorical(self.name, list(self.args))

    def flags(self, value) -> list[str]:
        """The flags for Optuna's value of this parameter."""
        if self.kind == "bool":
            return [f"--{self.name}" if value else f"--no-{self.name}"]
        if self.kind in ("float", "loguniform"):
            value = f"{value:.4g}"  # what the run gets, and what its command line says
        if self.kind == "log1m":  # 4 digits of 1 - gamma, not of gamma: 0.998766, not 0.9988
            value = str(decimal.Decimal(1) - decimal.Decimal(f"{value:.4g}"))
        words = shlex.split(str(value))
        if self.name == "flags":  # --compare: the value is a whole flag set
            return words
        if self.name == "hidden-width":
            return ["--hidden-sizes", *words, *words]
        return [f"--{self.name}", *words]

    def value_of(self, words: list[str], where: str):
        """Optuna's value for the flag's words as a user gives them (--enqueue): a number out of range is moved to
        the nearest end (a log scale cannot hold a 0), a choice must be one of the choices."""
        text = " ".join(words)
        if self.name == "hidden-width":
            if len(words) != 2 or words[0] != words[1]:
                fail(f"{where}: --hidden-sizes {text} is not two equal widths, which the searched hidden-width is")
            text = words[0]
        if self.kind == "choice":
            for choice in self.args:
                if choice == text or (numeric(choice) and numeric(text) and float(choice) == float(text)):
                    return choice
            fail(f"{where}: --{self.name} {text} is not one of the searched choices {','.join(self.args)}")
        try:
            number = int(text) if self.kind == "int" else float(text)
        except ValueError:
            fail(f"{where}: --{self.name} {text!r} is not {'an integer' if self.kind == 'int' else 'a number'}")
        low, high = self.args
        if not low <= number <= high:
            moved = min(max(number, low), high)
            say(f"{where}: --{self.name} {text} is outside the searched {low:g} to {high:g}: it runs with {moved:g}")
            number = moved
        return one_minus(number) if self.kind == "log1m" else number


def one_minus(x: float) -> float:
    """1 - x in decimal, so that 1 - 0.9995 is 0.0005 and not 0.0005000000000000004."""
    return float(decimal.Decimal(1) - decimal.Decimal(repr(x)))


def numeric(text: str) -> bool:
    try:
        float(text)
        return True
    except ValueError:
        return False


def parse_param(spec: str) -> Param:
    name, _, rest = spec.partition("=")
    kind, _, args = rest.partition(":")
    name = name.strip().removeprefix("--")
    if not name or kind not in KINDS:
        raise ValueError(
            f"bad --space entry {spec!r}: expected flag=float|loguniform|log1m|int:LO:HI, flag=choice:A,B or flag=bool"
        )
    if kind == "bool":
        return Param(name, kind, ())
    if kind == "choice":
        choices = tuple(c.strip() for c in args.split(","))
        if not all(choices):
            raise ValueError(f"bad --space entry {spec!r}: empty choice")
        return Param(name, kind, choices)
    try:
        low, high = (int(a) if kind == "int" else float(a) for a in args.split(":"))
    except ValueError:
        raise ValueError(f"bad --space entry {spec!r}: {kind} takes LO:HI numbers") from None
    if not low < high or (kind == "loguniform" and low <= 0):
        raise ValueError(f"bad --space entry {spec!r}: needs LO < HI" + (" and LO > 0" if kind == "loguniform" else ""))
    if kind == "log1m" and high >= 1:
        raise ValueError(f"bad --space entry {spec!r}: log1m samples 1 - value on a log scale, so needs HI < 1")
    return Param(name, kind, (low, high))


def flag_words(flag_set: str, where: str) -> dict[str, list[str]]:
    """A flag set as {flag name: its words}, as a user would type them (`--x v` or `--x=v`; a later one wins)."""
    try:
        words = shlex.split(flag_set)
    except ValueError as e:
        fail(f"{where}: {e}")
    given: dict[str, list[str]] = {}
    for word in words:
        if word.startswith("--"):
            name, eq, value = word[2:].partition("=")
            given[name] = [value] if eq else []
        elif not given:
            fail(f"{where}: {word!r} is not a flag")
        else:
            given[list(given)[-1]].append(word)
    return given


def enqueued_params(flag_set: str, params: list[Param], defaults: dict) -> dict:
    """An --enqueue flag set as Optuna's values of the space's parameters: the flags it gives, the script's
    defaults for the others."""
    where = f"--enqueue {flag_set!r}"
    by_name = {p.name: p for p in params}
    values = {}
    for name, words in flag_words(flag_set, where).items():
        bare = name.removeprefix("no-")
        if bare in by_name and by_name[bare].kind == "bool":
            if words:
                fail(f"{where}: --{name} takes no value")
            values[bare] = name == bare
            continue
        if name == "hidden-sizes" and "hidden-width" in by_name:
            name = "hidden-width"
        if name not in by_name:
            fail(f"{where}: --{name} is not searched (--space): it cannot be set per trial; put it in --fixed")
        values[name] = words
    out = {}
    for p in params:
        value = values.get(p.name)
        if value is None:  # the script's default
            value = defaults.get("hidden-sizes" if p.name == "hidden-width" else p.name)
            if value is None:
                fail(f"{where}: --{p.name} has no default to run with: give it")
            if p.kind != "bool":
                value = [str(v) for v in value] if isinstance(value, list) else [str(value)]
        out[p.key] = value if p.kind == "bool" else p.value_of(value, where)
    return out


def fit_minibatches(flags: list[str]) -> list[str]:
    """A sampled --num-minibatches that does not divide the rollout (possible only with a user's own shapes) is
    replaced by the largest number that divides both; the scripts would refuse it."""
    shape = ("--num-envs", "--num-steps", "--num-minibatches")
    value = {f: flags[i + 1] for i, f in enumerate(flags[:-1]) if f in shape}
    if len(value) == 3:
        batch = int(value["--num-envs"]) * int(value["--num-steps"])
        i = len(flags) - 1 - flags[::-1].index("--num-minibatches")
        flags = [*flags[: i + 1], str(math.gcd(int(flags[i + 1]), batch)), *flags[i + 2 :]]
    return flags


def script_defaults(script: str) -> dict:
    """The script's flags and their defaults, {"learning-rate": 0.0015, "hidden-sizes": [64, 64], ...}, from its
    Args dataclass, in a process of its own (the script imports torch, which the worker does not need)."""
    code = (
        "import dataclasses, json, sys; m = __import__(sys.argv[1]); "
        "print(json.dumps({k.replace('_', '-'): v for k, v in dataclasses.asdict(m.Args()).items()}))"
    )
    command = [sys.executable, "-c", code, script[:-3]]
    out = subprocess.run(command, capture_output=True, text=True, cwd=ROOT, env=run_env())
    if out.returncode != 0:
        fail(f"cannot read {script}'s defaults: {(out.stderr.strip().splitlines() or ['?'])[-1]}")
    return json.loads(out.stdout)


def script_flags(defaults: dict) -> set[str]:
    """The script's flag names from its defaults: a boolean is `x` and `no-x`, as tyro's command line has it."""
    return set(defaults) | {f"no-{name}" for name, value in defaults.items() if isinstance(value, bool)}


def unset_defaults(defaults: dict, params: list[Param], fixed: list[str]) -> dict:
    """The defaults a study's runs take: every flag neither searched, nor fixed, nor set by tune.py itself."""
    names = {"hidden-sizes" if p.name == "hidden-width" else p.name for p in params}
    names |= {w[2:].split("=")[0].removeprefix("no-") for w in fixed if w.startswith("--")}
    return {k: v for k, v in defaults.items() if k not in names | OWN_FLAGS}
