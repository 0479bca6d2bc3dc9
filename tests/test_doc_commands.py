"""Every shell command the README and docs show without running it (inline in prose, or in a fenced block
marked illustrative: tests/test_doc_blocks.py runs the others) is valid as written.

Its script or subcommand exists and its arguments parse with the real parser: ``opere-rl``'s, a benchmark's
or ``recipes/real_logs.py``'s argparse, or a hydra recipe's config composed with its overrides (an unknown
key or a bad value fails). A synopsis's placeholders are read as the arguments they stand for: an
UPPER-CASE name (``LOG``, ``DIR``; :data:`PLACEHOLDERS` gives the typed ones a value), ``[optional]``
parts included, ``...`` repeats dropped, ``key=value`` left out. A bare ``opere-rl SUBCOMMAND`` names a
subcommand, which must exist.
"""

from __future__ import annotations

import argparse
import importlib.util
import re
import shlex
import sys
from pathlib import Path
from unittest import mock

import pytest

from opere_rl.cli import build_parser
from tests.test_doc_blocks import FENCE, blocks
from tests.test_docs import subcommands

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
INLINE = re.compile(r"`([^`]+)`")
COMMAND = re.compile(r"(opere-rl|python) ")

#: What a typed placeholder stands for in a synopsis (``--world W --episodes N``).
PLACEHOLDERS = {"W": "corridor", "N": "2"}


def shown_commands(page: Path) -> list[str]:
    """The ``opere-rl`` and ``python`` commands ``page`` shows and no test runs: inline code spans (across line
    breaks) and the lines of illustrative bash blocks (continuations joined, comments and ``pip install``
    steps left out)."""
    text = page.read_text(encoding="utf-8")
    found = [" ".join(m[1].split()) for m in INLINE.finditer(FENCE.sub("", text))]
    for block in blocks(page):
        if block.mark == "illustrative" and block.lang == "bash":
            for line in block.code.replace("\\\n", " ").splitlines():
                found += [part.strip() for part in line.split("#", 1)[0].split("&&")]
    return [c for c in found if COMMAND.match(c)]


def arguments(tokens: list[str]) -> list[str]:
    """A synopsis's tokens as arguments: brackets and ``...`` repeats dropped, ``key=value`` left out, typed
    placeholders (:data:`PLACEHOLDERS`) given their value."""
    out = []
    for token in tokens:
        token = token.replace("[", "").replace("]", "").removesuffix("...")
        if token and token != "key=value":
            out.append(PLACEHOLDERS.get(token, token))
    return out


class Parsed(Exception):
    """Raised by a patched ``parse_args`` once the arguments parsed: the script stops before doing anything."""


def parses_with_main(path: Path, argv: list[str]) -> None:
    """Run ``path``'s ``main(argv)`` until its argparse parser has parsed ``argv`` (a parse error fails)."""
    spec = importlib.util.spec_from_file_location(f"doc_command_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    sys.path.insert(0, str(path.parent))
    sys.modules[spec.name] = module  # dataclasses look their module up there
    try:
        spec.loader.exec_module(module)
        original = argparse.ArgumentParser.parse_args

        def parse_then_stop(self, args=None, namespace=None):
            raise Parsed(original(self, args, namespace))

        with mock.patch.object(argparse.ArgumentParser, "parse_args", parse_then_stop), pytest.raises(Parsed):
            module.main(argv)
    finally:
        sys.path.remove(str(path.parent))
        del sys.modules[spec.name]


def composes(recipe: Path, overrides: list[str]) -> None:
    """The hydra config of ``recipe`` composes with ``overrides`` (hydra raises on an unknown key or bad value)."""
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(recipe.parent), version_base=None):
        compose(config_name=recipe.stem, overrides=overrides)


def check_command(command: str) -> None:
    tokens = arguments(shlex.split(command))
    program, rest = tokens[0], tokens[1:]
    if program == "opere-rl":
        parser = build_parser()
        names = subcommands(parser)
        if rest[0] == "SUBCOMMAND":  # the synopsis of every subcommand
            for name in names:
                with pytest.raises(SystemExit) as exit_:
                    parser.parse_args([name, *rest[1:]])
                assert exit_.value.code == 0, f"opere-rl {name} {' '.join(rest[1:])}"
        elif len(rest) == 1:
            assert rest[0] in names, f"no subcommand {rest[0]!r}"
        else:
            parser.parse_args(rest)
        return
    assert program == "python", command
    if rest[:2] == ["-m", "pytest"]:
        return
    script = ROOT / rest[0]
    assert script.is_file(), f"no script {rest[0]}"
    if script.with_suffix(".yaml").is_file():
        composes(script, rest[1:])
    else:
        parses_with_main(script, rest[1:])


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_every_shown_command_is_valid_as_written(page: Path) -> None:
    for command in shown_commands(page):
        try:
            check_command(command)
        except SystemExit as error:  # argparse's parse error
            pytest.fail(f"{page.name}: `{command}` does not parse (exit {error.code})")
        except Exception as error:
            pytest.fail(f"{page.name}: `{command}`: {type(error).__name__}: {error}")


def test_a_wrong_command_is_caught(tmp_path: Path) -> None:
    """A misspelt option or a bad value, an unknown config key, a missing script and a missing subcommand each
    fail; the extraction reads spans across line breaks and illustrative blocks."""
    from hydra.errors import ConfigCompositionException

    for wrong, error in [("opere-rl simulate --wolrd corridor --out DIR", SystemExit),
                         ("opere-rl simulate --world corridor --episodes many --out DIR", SystemExit),
                         ("python recipes/real_logs.py --episode-stepz 3", SystemExit),
                         ("python benchmarks/bench_speed.py --aginst e839f12", SystemExit),
                         ("python recipes/opere_mc_td.py sites=3", ConfigCompositionException),
                         ("python recipes/nothing.py", AssertionError), ("opere-rl convertt", AssertionError)]:
        with pytest.raises(error):
            check_command(wrong)
    page = tmp_path / "page.md"
    page.write_text("Run `opere-rl topics FILE` and\n`python recipes/opere_mc_td.py\nprotocol=site`.\n\n"
                    "<!-- doc-test: illustrative -->\n```bash\npip install -e . && opere-rl topics x.mcap  # c\n```\n")
    assert shown_commands(page) == ["opere-rl topics FILE", "python recipes/opere_mc_td.py protocol=site",
                                    "opere-rl topics x.mcap"]
