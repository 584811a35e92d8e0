"""The documentation: docs/cli.md is the parser's help, the README stays short, links resolve."""

from __future__ import annotations

import pathlib
import re

import pytest

from usd_retarget.cli import build_parser, reference

ROOT = pathlib.Path(__file__).resolve().parents[1]
CLI_MD = ROOT / "docs" / "cli.md"
REGENERATE = f"run `{reference.COMMAND}` from the repository root"


def _cli_md() -> str:
    text = CLI_MD.read_text(encoding="utf-8")
    made_with = re.search(r"Python (\d+\.\d+)\)", text)
    if made_with and made_with.group(1) != reference.python_version():
        pytest.skip(f"docs/cli.md was generated with Python {made_with.group(1)}; argparse's help "
                    f"layout may differ on Python {reference.python_version()}")
    return text


def test_cli_reference_is_generated_from_the_parser():
    assert _cli_md() == reference.markdown(), (
        f"docs/cli.md is not the parser's current help: {REGENERATE}")


def test_every_subcommand_help_is_in_the_cli_reference(monkeypatch):
    """Each subcommand's own --help (argparse at the page's width, from a fresh parser)."""
    text = _cli_md()
    monkeypatch.setenv("COLUMNS", str(reference.WIDTH + 2))  # argparse takes 2 off the terminal
    monkeypatch.setenv("NO_COLOR", "1")
    monkeypatch.delenv("FORCE_COLOR", raising=False)
    parser = build_parser()
    (sub,) = [a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction"]
    assert sub.choices, "no subcommands"
    for name, command in sub.choices.items():
        assert f"## usd-retarget {name}\n" in text, f"no section for {name}: {REGENERATE}"
        assert command.format_help() in text, f"`usd-retarget {name} --help` differs: {REGENERATE}"


def test_readme_is_short():
    lines = (ROOT / "README.md").read_text(encoding="utf-8").splitlines()
    assert len(lines) <= 300, f"README.md has {len(lines)} lines; move detail into docs/"


def _relative_links(text: str) -> list[str]:
    text = re.sub(r"^```.*?^```", "", text, flags=re.S | re.M)  # fenced code
    text = re.sub(r"`[^`\n]*`", "", text)                       # inline code
    targets = re.findall(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)", text)
    targets += re.findall(r"^\s*\[[^\]]+\]:\s*<?(\S+?)>?(?:\s|$)", text, flags=re.M)
    return [t for t in targets if not re.match(r"[a-z][a-z0-9+.-]*:|#", t, flags=re.I)]


@pytest.mark.parametrize("page", ["README.md"] + sorted(
    str(p.relative_to(ROOT)) for p in (ROOT / "docs").glob("*.md")))
def test_relative_links_resolve(page):
    path = ROOT / page
    links = _relative_links(path.read_text(encoding="utf-8"))
    missing = [link for link in links
               if not (path.parent / link.split("#", 1)[0]).exists()]
    assert not missing, f"{page} links to missing files: {missing}"


def _anchors(path: pathlib.Path) -> set[str]:
    """GitHub's heading anchors of a Markdown page: lower case, punctuation but - dropped, spaces -."""
    text = re.sub(r"^```.*?^```", "", path.read_text(encoding="utf-8"), flags=re.S | re.M)
    return {re.sub(r"[^\w\- ]", "", h.replace("`", "").strip().lower()).replace(" ", "-")
            for h in re.findall(r"^#+ (.*)$", text, flags=re.M)}


@pytest.mark.parametrize("page", ["README.md"] + sorted(
    str(p.relative_to(ROOT)) for p in (ROOT / "docs").glob("*.md")))
def test_links_to_headings_name_a_heading(page):
    """A link to page#heading (or #heading on the same page) names a heading that exists: a
    section removed or renamed leaves no dangling link behind."""
    path = ROOT / page
    text = re.sub(r"^```.*?^```", "", path.read_text(encoding="utf-8"), flags=re.S | re.M)
    text = re.sub(r"`[^`\n]*`", "", text)
    dangling = []
    for target, anchor in re.findall(r"\]\(\s*<?([^)\s>#]*)#([^)\s>]+)>?\s*\)", text):
        if re.match(r"[a-z][a-z0-9+.-]*:", target, flags=re.I):
            continue                                         # another site
        linked = path.parent / target if target else path
        if linked.suffix == ".md" and linked.exists() and anchor not in _anchors(linked):
            dangling.append(f"{target}#{anchor}")
    assert not dangling, f"{page} links to headings that do not exist: {dangling}"


def test_readme_keeps_the_quick_start_lines_ci_runs():
    """.ci/run takes the two commands from the README with these sed patterns."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    assert re.search(r"^    python3 -m venv \.venv .*$", text, flags=re.M)
    assert re.search(r"^    \.venv/bin/pytest.*$", text, flags=re.M)
