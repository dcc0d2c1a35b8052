"""The paper's LIBERO-PRO table (Table "LIBERO-PRO perturbation breakdown") from grid results.

One row per label (results of `libero_pro_grid.py`, any number of files); per suite the object,
position, semantic and task success rates (%) and the suite mean, the arithmetic mean of the
four (shown once all four exist); last, the average suite mean over complete suites.

    python -m examples.libero.render_libero_pro outputs/libero_pro/*.jsonl
"""

import argparse
import json
from pathlib import Path

from examples.libero.libero_pro_grid import PERTURBATIONS, SUITES

SHORT = {"object": "Obj.", "position": "Pos.", "semantic": "Sem.", "task": "Task"}


def load(paths: list[Path]) -> dict[str, dict[tuple[str, str], float]]:
    """{label: {(suite, perturbation): pc_success}}; a later row of a cell replaces an earlier one."""
    table: dict[str, dict[tuple[str, str], float]] = {}
    for path in paths:
        for line in path.read_text().splitlines():
            if line.strip():
                row = json.loads(line)
                table.setdefault(row["label"], {})[(row["suite"], row["perturbation"])] = row["pc_success"]
    return table


def render(table: dict[str, dict[tuple[str, str], float]]) -> str:
    header = ["method"]
    for suite in SUITES:
        header += [f"{suite} {SHORT[p]}" for p in PERTURBATIONS] + [f"{suite} mean"]
    header.append("avg suite mean")
    lines = ["| " + " | ".join(header) + " |", "|---" * len(header) + "|"]
    for label, cells in table.items():
        row, means = [label], []
        for suite in SUITES:
            values = [cells.get((suite, p)) for p in PERTURBATIONS]
            row += ["–" if v is None else f"{v:.1f}" for v in values]
            complete = all(v is not None for v in values)
            if complete:
                means.append(sum(values) / len(values))
            row.append(f"{means[-1]:.1f}" if complete else "–")
        row.append(f"{sum(means) / len(means):.1f}" if means else "–")
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def main():
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("results", nargs="+", type=Path)
    print(render(load(parser.parse_args().results)))


if __name__ == "__main__":
    main()
