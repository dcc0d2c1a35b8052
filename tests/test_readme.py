"""README names only what exists: each code name in "Where the paper is in the code" is defined in
the package, each field of the configuration table is a `CRConfig` field, each `Class.member` of
the package that README or benchmarks/README.md cites is defined, and each Python file they
name is in the repository."""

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


def repository_files() -> set[str]:
    return {
        path.relative_to(ROOT).as_posix()
        for top in ROOT.iterdir() if not top.name.startswith(".")  # not the venvs, not .git
        for path in (top, *top.rglob("*"))
    }  # fmt: skip


def test_every_code_name_readme_maps_an_equation_to_exists():
    names = defined_names()
    files = repository_files()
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


def test_every_class_or_module_member_the_readmes_cite_exists():
    """`Class.member` of a package class and `module.name` of a package module (defined there, not
    imported)."""
    names = defined_names()
    classes = {name for name in names if "." not in name and name[0].isupper()}
    modules = {path.stem: path for path in (ROOT / "lerobot_policy_cr").rglob("*.py")}
    text = README + (ROOT / "benchmarks" / "README.md").read_text()
    extensions = ("py", "json", "jsonl", "md", "safetensors", "png")  # file names, not members
    cited_members = {(c, m) for c, m in re.findall(r"`(\w+)\.(\w+)`", text) if m not in extensions}
    missing = [f"{c}.{m}" for c, m in cited_members if c in classes and f"{c}.{m}" not in names]
    for module, name in cited_members:
        if module in modules and module not in classes:
            if not re.search(rf"^(?:def|class) {name}\b|^{name} = ", modules[module].read_text(), re.M):
                missing.append(f"{module}.{name}")
    assert len([c for c, _ in cited_members if c in classes or c in modules]) > 10
    assert sorted(missing) == []


def test_every_python_file_the_readmes_name_exists():
    files = repository_files()
    cited_files = set()
    for readme in (README, (ROOT / "benchmarks" / "README.md").read_text()):
        cited_files |= set(re.findall(r"(?<![\w/.])((?:[\w-]+/)*[\w-]+\.py)\b", readme))
    assert len(cited_files) > 10
    missing = [
        name
        for name in cited_files
        if not {name, f"lerobot_policy_cr/{name}", f"tests/{name}", f"benchmarks/{name}", f"examples/{name}"}
        & files
    ]
    assert sorted(missing) == []
