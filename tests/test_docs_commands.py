"""Every command the docs show parses against the real command lines, so the docs cannot drift
from the CLI: the shell code blocks of README.md and benchmarks/README.md, and those in the "How
to ..." sections of docs/*.md, are read at test time. A `python -m MODULE ...` line is parsed by
that module's argparse parser (flags exist, values parse and are valid choices, study names
exist, benchmark parts and --set keys are known); a `make TARGET VAR=value` line names a target
and variables of the Makefile, and the target's recipe, expanded with them, is parsed the same way.
Nothing runs and nothing compiles."""
import argparse
import contextlib
import io
import pathlib
import re
import shlex

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
WHOLE = ("README.md", "benchmarks/README.md")  # every shell block
SECTIONS = "docs/*.md"                          # the shell blocks of "How to ..." sections
SHELL = {"", "bash", "sh", "shell", "console"}
EXTERNAL = {"pip", "pytest", "venv"}            # modules not of this project: not parsed here
SPLIT = {"&&", "||", ";", "|", "&"}


def _blocks(text: str, how_to_only: bool):
    """(heading, code) of each shell code block of a markdown text."""
    heading, fence, code = "", None, []
    for line in text.splitlines():
        if fence is None:
            if line.startswith("#"):
                heading = line.lstrip("#").strip()
            elif line.startswith("```"):
                fence, code = line[3:].strip(), []
        elif line.startswith("```"):
            if fence in SHELL and (not how_to_only or heading.lower().startswith("how to")):
                yield heading, "\n".join(code)
            fence = None
        else:
            code.append(line)


def _commands(code: str):
    """Each simple command of a shell block as a token list (continuations joined, comments,
    separators and leading VAR=value assignments removed)."""
    for line in code.replace("\\\n", " ").splitlines():
        tokens, cmd = [], []
        for tok in shlex.split(line, comments=True):
            end = tok.endswith(";") and tok != ";"
            tok = tok.rstrip(";") if end else tok
            if tok in SPLIT:
                tokens.append(cmd)
                cmd = []
            else:
                cmd.append(tok)
            if end:
                tokens.append(cmd)
                cmd = []
        tokens.append(cmd)
        for cmd in tokens:
            while cmd and re.fullmatch(r"[A-Za-z_]\w*=.*", cmd[0]):
                cmd = cmd[1:]
            if cmd:
                yield cmd


def _doc_commands():
    files = [ROOT / f for f in WHOLE] + sorted(ROOT.glob(SECTIONS))
    out = []
    for path in files:
        how_to = path.match(SECTIONS)
        for heading, code in _blocks(path.read_text(), how_to_only=how_to):
            for cmd in _commands(code):
                if cmd[0] == "make" or _python_module(cmd):
                    out.append(pytest.param(cmd, id=f"{path.relative_to(ROOT)}: {' '.join(cmd)[:70]}"))
    return out


def _python_module(cmd):
    """(module, argv) of a `python[3] -m MODULE ...` command, else None."""
    for i, tok in enumerate(cmd[:-2]):
        if re.fullmatch(r"(.*/)?python3?(\.\d+)?|\$\(PY\)", tok) and cmd[i + 1] == "-m":
            return cmd[i + 2], cmd[i + 3:]
    return None


def _parse(ap: argparse.ArgumentParser, argv):
    """ap's namespace for argv, or the test fails with argparse's message (--help passes)."""
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            return ap.parse_args(argv)
    except SystemExit as e:
        if e.code == 0:
            return None
        pytest.fail(f"{ap.prog} {' '.join(argv)}: {err.getvalue().strip().splitlines()[-1]}")


def _check_gmbcd_jax(argv):
    from gmbcd_jax import cli
    args = _parse(cli._parser(), argv)
    if args is not None and args.command == "experiment":
        from gmbcd_jax.config import ALGORITHMS, PRESETS
        known = {p.stem for p in (ROOT / "experiments").glob("*.yaml")}
        assert args.name in known or (ROOT / args.name).exists(), \
            f"study {args.name!r}: not one of {sorted(known)} nor a file"
        assert set((args.algos or "game_mbcd").split(",")) <= set(ALGORITHMS), args.algos
        assert args.preset in (None, *PRESETS), args.preset


def _check_benchmarks_run(argv):
    from benchmarks import bench_trainer, run
    args = _parse(run.parser(), argv)
    if args is None:
        return
    parts = [p for p in (args.only + "," + args.skip).split(",") if p]
    parts += [item.split("=")[0] for item in args.budget.split(",") if item]
    assert set(parts) <= set(run.PARTS), f"unknown parts {sorted(set(parts) - set(run.PARTS))}"
    bench_trainer.config(args.preset, run.trainer_algorithm(args), run.set_overrides(args.set))


def _check_bench_part(module, argv):
    import importlib
    mod = importlib.import_module(module)
    choices = set(mod.PRESETS) | ({"study"} if module == "benchmarks.bench_env" else set())
    assert not argv or argv[0] in choices, f"{module} {argv[0]!r}: not one of {sorted(choices)}"


def _check_python(module, argv):
    if module.split(".")[0] in EXTERNAL:
        return
    if module == "gmbcd_jax":
        _check_gmbcd_jax(argv)
    elif module == "benchmarks.run":
        _check_benchmarks_run(argv)
    elif re.fullmatch(r"benchmarks\.bench_\w+", module):
        _check_bench_part(module, argv)
    else:
        pytest.fail(f"python -m {module}: no parser known to this test (add one)")


# --- the Makefile ---------------------------------------------------------------------------

def _makefile():
    """(variable definitions, {target: recipe lines}) of the Makefile."""
    defs, rules, target = {}, {}, None
    for line in (ROOT / "Makefile").read_text().replace("\\\n", " ").splitlines():
        if line.startswith("\t") and target:
            rules[target].append(line.strip())
            continue
        m = re.match(r"([A-Za-z_]\w*)\s*(\?=|:=|=)\s*(.*)$", line)
        if m:
            defs[m.group(1)] = m.group(3).strip()
            continue
        m = re.match(r"([^\s#:=][^:=]*):(?!=)", line)
        target = None
        if m and not m.group(1).startswith("."):
            for t in m.group(1).split():
                rules.setdefault(t, [])
            target = m.group(1).split()[0]
    return defs, rules


def _expand(text: str, given: dict, defs: dict) -> str:
    """Make's expansion of $(VAR) and $(if $(VAR),...) with the command line's variables."""
    out, i = [], 0
    while i < len(text):
        if text.startswith("$(", i):
            depth, j = 1, i + 2
            while depth:
                depth += {"(": 1, ")": -1}.get(text[j], 0)
                j += 1
            inner = text[i + 2:j - 1]
            if inner.startswith("if "):
                depth, k = 0, 3
                while not (depth == 0 and inner[k] == ","):
                    depth += {"(": 1, ")": -1}.get(inner[k], 0)
                    k += 1
                cond = _expand(inner[3:k], given, defs).strip()
                out.append(_expand(inner[k + 1:], given, defs) if cond else "")
            else:
                out.append(given[inner] if inner in given else _expand(defs.get(inner, ""), given, defs))
            i = j
        else:
            out.append(text[i])
            i += 1
    return "".join(out)


def _check_make(argv):
    defs, rules = _makefile()
    given = dict(a.split("=", 1) for a in argv if "=" in a)
    targets = [a for a in argv if "=" not in a and not a.startswith("-")] or [next(iter(rules))]
    used = set(re.findall(r"\$\((\w+)\)", (ROOT / "Makefile").read_text())) | set(defs)
    assert set(given) <= used, f"make variables {sorted(set(given) - used)} are not the Makefile's"
    for t in targets:
        assert t in rules, f"make {t}: no such target (of {sorted(rules)})"
        for line in rules[t]:
            cmd = shlex.split(_expand(line, given, defs))
            mod = _python_module(cmd)
            if mod:
                _check_python(*mod)


@pytest.mark.parametrize("cmd", _doc_commands())
def test_doc_command_parses(cmd):
    if cmd[0] == "make":
        _check_make(cmd[1:])
    else:
        _check_python(*_python_module(cmd))


def test_the_docs_show_commands():
    """The extraction finds the set-up commands and the harness's measuring commands."""
    shown = [" ".join(p.values[0]) for p in _doc_commands()]
    assert "make experiment NAME=drift_leg" in shown and "make test" in shown
    assert any(c.startswith("python3 -m benchmarks.run --preset thesis") for c in shown)


def test_every_makefile_flag_is_a_flag_of_its_command():
    """Each optional variable's flag in a recipe ($(if $(VAR),--flag ...)) is one the recipe's
    command accepts: the recipe expanded with every such variable set parses."""
    from benchmarks import run
    from gmbcd_jax import cli
    defs, rules = _makefile()
    optional = set(re.findall(r"\$\(if \$\((\w+)\)", (ROOT / "Makefile").read_text()))
    samples = {"SEEDS": "2", "STEPS": "1000", "ALGOS": "game_mbcd", "OUT": "out", "FORCE": "1"}
    checked = 0
    for target, lines in rules.items():
        for line in lines:
            for preset in ("thesis", "tiny" if target == "bench" else "quick"):
                given = {v: samples.get(v, preset if v == "PRESET" else "x") for v in optional}
                mod = _python_module(shlex.split(_expand(line, given, defs)))
                if mod and mod[0] in ("gmbcd_jax", "benchmarks.run"):
                    ap = cli._parser() if mod[0] == "gmbcd_jax" else run.parser()
                    _parse(ap, mod[1])
                    checked += 1
    assert checked >= 4  # experiment, results and bench, each at two presets
