"""The commands the docs give still run: every `python <script>.py`, `python -m <module>` and `torchrun ... <script>.py`
in the README, the experiment log, the measurements and results/README.md names a module that exists and only flags
its parser knows. Values are not checked (the log writes placeholders such as <RUN> and S); the flags are what a
renamed or removed option breaks."""
import argparse
import importlib
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ["README.md", "docs/EXPERIMENTS.md", "docs/MEASUREMENTS.md", "results/README.md"]
FOREIGN = {"pytest", "venv", "pip"}  # modules of other tools the docs run
# a command: the script or module, then its arguments up to the end of the shell command
COMMAND = re.compile(r"(?:python (?:-m ([\w.]*\w)(?![\w.<])|([\w/]+)\.py)|torchrun [^`]*?(?<![\w/])(\w+)\.py)"
                     r"((?:(?!&&|\|\||[;|#)]).)*)")
FLAG = re.compile(r"(?<![\w-])--([a-z][\w-]*)")


def code_spans(text: str):
    """The text of every fenced block line (a trailing backslash joins the next line) and every inline code span
    (line breaks inside it read as spaces)."""
    parts = re.split(r"^\s*```.*$", text, flags=re.M)
    for i, part in enumerate(parts):
        if i % 2:
            yield from part.replace("\\\n", " ").split("\n")
        else:
            yield from (s.replace("\n", " ") for s in re.findall(r"`([^`]+)`", part))


def doc_commands() -> list[tuple[str, str, list[str]]]:
    """(doc, module, flags given) for every project command in DOCS."""
    found = []
    for doc in DOCS:
        for span in code_spans((ROOT / doc).read_text()):
            for m in COMMAND.finditer(span):
                module = m.group(1) or (m.group(2) or m.group(3)).replace("/", ".")
                if module not in FOREIGN:
                    found.append((doc, module, [f.split("=")[0] for f in FLAG.findall(m.group(4))]))
    return found


class _Parsed(Exception):
    pass


def parser_flags(module: str, monkeypatch) -> set[str]:
    """The option names of the parser that module's main() builds, read at its parse_args call (nothing runs)."""
    seen: set[str] = set()

    def collect(parser, *args, **kwargs):
        todo = [parser]
        while todo:
            p = todo.pop()
            seen.update(o[2:] for o in p._option_string_actions if o.startswith("--"))
            todo += [sp for a in p._actions if isinstance(a, argparse._SubParsersAction) for sp in a.choices.values()]
        raise _Parsed

    with monkeypatch.context() as mp:
        mp.setattr(argparse.ArgumentParser, "parse_args", collect)
        main = importlib.import_module(module).main
        with pytest.raises(_Parsed):
            main([]) if main.__code__.co_argcount else main()
    return seen


def test_the_docs_commands_name_modules_and_flags_that_exist(monkeypatch):
    commands = doc_commands()
    assert len(commands) > 300 and {"lfm", "csd", "sim_eval", "analysis.results"} <= {m for _, m, _ in commands}
    known, wrong = {}, []
    for doc, module, flags in commands:
        if module not in known:
            try:
                known[module] = parser_flags(module, monkeypatch)
            except ModuleNotFoundError:
                known[module] = None
        if known[module] is None:
            wrong.append(f"{doc}: python -m {module}: no such module")
        else:
            wrong += [f"{doc}: {module} --{f}: no such flag" for f in flags if f not in known[module]]
    assert not wrong, "\n".join(sorted(set(wrong)))


def test_the_check_sees_a_wrong_flag_and_a_missing_module(monkeypatch, tmp_path):
    """The check itself: a doc line with a flag lfm.py lacks and a module that does not exist are both reported."""
    text = "run `python lfm.py --init none --no_such_flag 3` then\n```\npython -m analysis.nowhere \\\n  --x 1\n```\n"
    spans = list(code_spans(text))
    found = [(m.group(1) or m.group(2), FLAG.findall(m.group(4))) for s in spans for m in COMMAND.finditer(s)]
    assert found == [("lfm", ["init", "no_such_flag"]), ("analysis.nowhere", ["x"])]
    assert "init" in parser_flags("lfm", monkeypatch) and "no_such_flag" not in parser_flags("lfm", monkeypatch)
    with pytest.raises(ModuleNotFoundError):
        parser_flags("analysis.nowhere", monkeypatch)
