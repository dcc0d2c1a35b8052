"""README names only what exists: each code name in "Where the paper is in the code" is defined in
the package, each field of the configuration table is a `CRConfig` field, each file it names is
in the repository."""

import dataclasses
import re
from pathlib import Path

from lerobot_policy_cr import CRConfig

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def table(heading: str) -> list[list[str]]:
    """The rows (cells) of the first table after `heading`, without its header."""
    lines = []
    for line in README[README.index(heading) :].splitlines()[1:]:
        if line.startswith("|"):
            lines.append(line)
        elif lines:
            break
    return [[cell.strip() for cell in line.strip("|").split("|")] for line in lines[2:]]


def cited(cell: str) -> list[str]:
    return re.findall(r"`([^`]+)`", cell)


def defined_names() -> set[str]:
    """Every function, class and method name (`Class.method` too) and module-level name of the package."""
    names = set()
    for source in (ROOT / "lerobot_policy_cr").rglob("*.py"):
        text = source.read_text()
        names |= set(re.findall(r"^(?:def|class) (\w+)", text, re.M))
        names |= set(re.findall(r"^(\w+) = ", text, re.M))
        for cls, body in re.findall(r"^class (\w+).*?:\n((?:(?:    .*)?\n)+)", text, re.M):
            names |= {f"{cls}.{method}" for method in re.findall(r"^    def (\w+)", body, re.M)}
            names |= {f"{cls}.{field}" for field in re.findall(r"^    (\w+): ", body, re.M)}
    return names


def test_every_code_name_readme_maps_an_equation_to_exists():
    names = defined_names()
    files = {
        path.relative_to(ROOT).as_posix()
        for top in ROOT.iterdir() if not top.name.startswith(".")  # not the venvs, not .git
        for path in (top, *top.rglob("*"))
    }  # fmt: skip
    rows = table("## Where the paper is in the code")
    assert len(rows) > 10
    missing = []
    for _, code in rows:
        for name in cited(code):
            if name.endswith((".py", "/")):  # a file of the package, or a path from the root
                if not {f"lerobot_policy_cr/{name}".rstrip("/"), name.rstrip("/")} & files:
                    missing.append(name)
            elif name not in names:
                missing.append(name)
    assert missing == []


def test_every_field_of_the_configuration_table_is_a_crconfig_field():
    fields = {f.name for f in dataclasses.fields(CRConfig)}
    rows = table("## Configuration")
    assert len(rows) > 15
    named = [name for first, *_ in rows for name in cited(first)]
    assert [name for name in named if name not in fields] == []
