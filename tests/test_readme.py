"""README names only what exists: each code name in "Where the paper is in the code" is defined in
the package, each field of the configuration table is a `CRConfig` field, and each `Class.member`
or `module.name` of the repository's code, each Python file and each `python -m` module that a
README (README.md, benchmarks/, tests/, examples/) cites is there."""

import dataclasses
import re
from pathlib import Path

from lerobot_policy_cr import CRConfig

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
CODE = ("lerobot_policy_cr", "benchmarks", "examples")  # where a README's code names are defined
READMES = [ROOT / "README.md", *(ROOT / top / "README.md" for top in ("benchmarks", "tests")),
           *sorted((ROOT / "examples").glob("*/README.md"))]  # fmt: skip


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


def sources(tops=("lerobot_policy_cr",)) -> list[Path]:
    return [source for top in tops for source in sorted((ROOT / top).rglob("*.py"))]


def module_names(text: str) -> set[str]:
    """The functions, classes and module-level names (annotated ones too) a module defines."""
    pattern = r"^(?:def|class) (\w+)|^(\w+)(?:: [^=\n]+)? = "
    return {name for pair in re.findall(pattern, text, re.M) for name in pair if name}


def defined_names(tops=("lerobot_policy_cr",)) -> set[str]:
    """Every function, class and method name (`Class.method` too) and module-level name of the package
    (or of the `tops` given)."""
    names = set()
    for source in sources(tops):
        text = source.read_text()
        names |= module_names(text)
        for cls, body in re.findall(r"^class (\w+).*?:\n((?:(?:    .*)?\n)+)", text, re.M):
            names |= {f"{cls}.{method}" for method in re.findall(r"^    def (\w+)", body, re.M)}
            names |= {f"{cls}.{field}" for field in re.findall(r"^    (\w+): ", body, re.M)}
            names |= {f"{cls}.{attribute}" for attribute in re.findall(r"self\.(\w+)(?:: [^=\n]+)? = ", body)}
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


def readmes_text() -> str:
    return "\n".join(readme.read_text() for readme in READMES)


def test_every_class_or_module_member_the_readmes_cite_exists():
    """`Class.member` of a class and `module.name` of a module of the repository's code (defined
    there, not imported)."""
    names = defined_names(CODE)
    classes = {name for name in names if "." not in name and name[0].isupper()}
    modules = {path.stem: path for path in sources(CODE) if path.stem != "__init__"}
    text = readmes_text()
    extensions = ("py", "json", "jsonl", "md", "safetensors", "png", "sh")  # file names, not members
    cited_members = {
        (c, m)
        for c, m in re.findall(r"`(\w+)\.(\w+)`", text)
        if m not in extensions and "__mutmut_" not in m  # tests/README's mutants name code measured once
    }
    missing = [f"{c}.{m}" for c, m in cited_members if c in classes and f"{c}.{m}" not in names]
    missing += [
        f"{module}.{name}"
        for module, name in cited_members
        if module in modules and module not in classes and name not in module_names(modules[module].read_text())
    ]
    assert len([c for c, _ in cited_members if c in classes or c in modules]) > 10
    assert sorted(missing) == []


def test_every_python_file_and_module_the_readmes_name_exists():
    files = repository_files()
    text = readmes_text()
    cited_files = set(re.findall(r"(?<![\w/.])((?:[\w-]+/)*[\w-]+\.py)\b", text))
    assert len(cited_files) > 10
    missing = [
        name
        for name in cited_files
        if not {name, *(f"{top}/{name}" for top in (*CODE, "tests", "examples/libero"))} & files
    ]
    cited_modules = set(re.findall(r"python -m ([\w.]*\w)\b(?![.<…])", text)) - {"pytest", "pip", "venv"}
    assert len(cited_modules) > 10
    missing += [
        module
        for module in cited_modules
        if not {f"{module.replace('.', '/')}.py", f"{module.replace('.', '/')}/__init__.py"} & files
    ]
    assert sorted(missing) == []
