"""The docs say what the code does: every ``hst`` command they show names subcommands, flags and choices
the parser has, and every ``hstorch`` name they mention can be imported."""

from __future__ import annotations

import argparse
import importlib
import re
from pathlib import Path

import pytest

from hstorch.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), *sorted((ROOT / "examples").rglob("*.md"))]
NOT_MODULES = {"hstorch.json"}  # the metadata file inside an exported model, not a module


def _subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def hst_commands(text: str) -> list[str]:
    """The ``hst ...`` commands of a markdown text: in backticks, and on the lines of its code blocks (shell
    line continuations joined; a command ends at ``;``, ``&&``, a pipe or a comment)."""
    text = re.sub(r"[ \t]*\\\n\s*", " ", text)
    found = re.findall(r"`(hst [^`]+)`", text)
    block = False
    for line in text.splitlines():
        if line.lstrip().startswith("```"):
            block = not block
        elif block:
            found += [m.group(1) for m in re.finditer(r"(?:^|[;&|(]\s*|\$ )(hst [^;&|#)]+)", line.strip())]
    return found


def command_problems(command: str, parser: argparse.ArgumentParser) -> list[str]:
    """What in ``command`` the parser does not know: a flag of another subcommand, a value outside a flag's
    choices (placeholders such as ``SCENE``, ``<name>`` or ``a|b`` are left alone). Empty for a command
    without a subcommand (``hst`` in a sentence)."""
    tokens = command.split()
    at, i = parser, 1
    while i < len(tokens) and tokens[i] in _subcommands(at):
        at, i = _subcommands(at)[tokens[i]], i + 1
    if at is parser:
        return []
    actions = {s: a for a in at._actions for s in a.option_strings}
    problems = []
    for j in range(i, len(tokens)):
        flag = tokens[j].split("=")[0].rstrip(".,:;)'\"`")
        if not flag.startswith("--") or flag == "--":
            continue
        action = actions.get(flag)
        if action is None:
            problems.append(f"{flag} is not a flag of `{' '.join(tokens[:i])}`")
            continue
        value = tokens[j].partition("=")[2] if "=" in tokens[j] else (tokens[j + 1] if j + 1 < len(tokens) else "")
        value = value.strip("`'\".,;)")
        if not action.choices or not value or value.startswith("-") or re.search(r"[A-Z<>{}\[\]|]|\.\.\.", value):
            continue
        try:
            value = action.type(value) if action.type else value
        except (TypeError, ValueError):
            pass
        if value not in action.choices:
            problems.append(f"{flag} {value!r} is not one of {sorted(map(str, action.choices))}")
    return problems


def python_names(text: str) -> list[str]:
    """The ``hstorch`` names of a markdown text: ``from hstorch.x import a, b`` and dotted names in
    backticks (a name ending in ``*`` stands for several and is left out)."""
    names = []
    for m in re.finditer(r"from (hstorch[\w.]*) import (?:\(([\w, \n]+)\)|([\w, ]+))", text):
        names += [f"{m.group(1)}.{n.strip()}" for n in (m.group(2) or m.group(3)).split(",") if n.strip()]
    names += [m.group(1) for m in re.finditer(r"`(hstorch(?:\.\w+)+)(?![\w*.])", text)]
    return [n for n in names if n not in NOT_MODULES]


def resolves(name: str) -> bool:
    parts = name.split(".")
    for k in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:k]))
        except ImportError:
            continue
        for attr in parts[k:]:
            if not hasattr(obj, attr):
                return False
            obj = getattr(obj, attr)
        return True
    return False


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_hst_command_in_the_docs_parses(doc):
    parser = build_parser()
    problems = [f"{c[:90]!r}: {p}" for c in hst_commands(doc.read_text()) for p in command_problems(c, parser)]
    assert not problems, "\n".join(problems)


def test_the_docs_show_many_commands():
    assert sum(len(hst_commands(d.read_text())) for d in DOCS) > 200


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_hstorch_name_in_the_docs_imports(doc):
    missing = [n for n in python_names(doc.read_text()) if not resolves(n)]
    assert not missing, f"{doc.name} names {missing}, which do not import"


def test_the_checks_find_what_is_wrong():
    parser = build_parser()
    assert command_problems("hst eval --pretrained eth_ucy --scene all", parser) == []
    assert command_problems("hst eval --scenes all", parser) == ["--scenes is not a flag of `hst eval`"]
    assert command_problems("hst data convert --map-topic /map --dt 0.4", parser) == []
    assert command_problems("hst data synth --map-topic /map", parser)  # another subcommand's flag
    assert command_problems("hst eval --dataset nowhere", parser)
    assert command_problems("hst eval --dataset SET --scene SCENE", parser) == []
    assert command_problems("hst in a sentence --anything", parser) == []
    text = "```bash\nhst train --out r \\\n    --max-step 5 && hst eval --k 3\n```\nand `hst models --x`"
    assert hst_commands(text) == ["hst models --x", "hst train --out r --max-step 5 ", "hst eval --k 3"]
    assert python_names("`hstorch.Predictor`, `hstorch.data.jrdb.read_*`\nfrom hstorch.viz import (a,\n b)") == [
        "hstorch.viz.a", "hstorch.viz.b", "hstorch.Predictor"]
    assert resolves("hstorch.Predictor") and resolves("hstorch.deploy.ros.NODE_PARAMETERS")
    assert not resolves("hstorch.pose.NoSuchThing") and not resolves("hstorch.nowhere.thing")
