"""Where CR's extra time goes (issue 29): `torch.profiler` over the compiled sampler and training
step at bench size, π0.5 beside CR, and CR with each of its two network changes off alone
(thoughts, the chunk-causal mask).

    python -m benchmarks.profile_cr                       # compiled (inductor, --compile-mode default)
    python -m benchmarks.profile_cr --eager --threads 1   # eager, on one core beside other work

For each model: the median wall time of an inference call (batch 1) and a training step (batch 4,
as `cost_cr.py`), the profiler's self time per call in groups of ops (`GROUPS`: inductor's
C++ kernels, recorded by name with `cpp.enable_kernel_profile`, the compiled graphs' Python
wrappers, dynamo's guard checks, ...; what no op covers is Python between them), the ops that take
the most self time, and what dynamo did (graphs, graph breaks, recompiles). Writes
`results/profile.json`.
"""

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch
from torch._dynamo.utils import counters
from torch.profiler import ProfilerActivity, profile

from benchmarks.cost_cr import build, cr_config, steps, train_batch_size
from benchmarks.grid import RESULTS_DIR

MODELS = {  # name: (model, cr_config overrides)
    "pi05": ("pi05", {}),
    "cr": ("cr", {}),
    "cr_no_thoughts": ("cr", {"slots": 0}),
    "cr_no_chunk_causal": ("cr", {"use_chunk_causal_mask": False}),
}
GROUPS = {  # first match wins, on the op's name
    "inductor kernels": ("cpp_fused", "graph_", "triton_"),
    "compiled-graph calls": ("## Call CompiledFxGraph", "CompiledFunction"),  # their Python wrappers
    "dynamo guards": ("TorchDynamo Cache Lookup",),
    "optimizer (Python)": ("Optimizer.",),
    "matrix products": ("aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm", "aten::linear", "aten::matmul",
                        "aten::_scaled_dot_product", "aten::convolution", "aten::mkldnn_convolution"),
    "concatenation": ("aten::cat",),
}  # fmt: skip


def group_of(name: str) -> str:
    return next((group for group, prefixes in GROUPS.items() if name.startswith(prefixes)), "other aten")


def profiled(fn, repeats: int) -> dict:
    """Median wall seconds per call, profiler self time per call by group and the top ops."""
    walls = []
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(repeats):
            start = time.perf_counter()
            fn()
            walls.append(time.perf_counter() - start)
    events = [
        e for e in prof.key_averages() if not e.key.startswith(("ProfilerStep", "Torch-Compiled Region"))
    ]
    per_call = {e.key: e.self_cpu_time_total / 1e6 / repeats for e in events}
    groups = {group: 0.0 for group in (*GROUPS, "other aten")}
    for name, seconds in per_call.items():
        groups[group_of(name)] += seconds
    wall = statistics.median(walls)
    groups["outside ops (Python)"] = max(wall - sum(groups.values()), 0.0)
    top = sorted(per_call.items(), key=lambda kv: -kv[1])[:12]
    return {"wall_s": wall, "groups_s": groups, "top_ops_s": dict(top)}


def dynamo_stats() -> dict:
    return {
        "graphs": counters["stats"]["unique_graphs"],
        "graph_breaks": sum(counters["graph_break"].values()),
        "recompiles": sum(counters["recompiles"].values()),
    }


def main():
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--size", default="bench", choices=("tiny", "bench"))
    parser.add_argument("--eager", action="store_true", help="profile eager passes instead of compiled")
    parser.add_argument("--compile-mode", default="default")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--repeats", type=int, default=10, help="inference calls profiled per model")
    parser.add_argument("--train-repeats", type=int, default=3)
    parser.add_argument("--models", default=",".join(MODELS))
    parser.add_argument("--output", default=str(RESULTS_DIR / "profile.json"))
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch._inductor.config.cpp.enable_kernel_profile = True
    compiled = {} if args.eager else {"compile_model": True, "compile_mode": args.compile_mode}
    report = {
        "command": " ".join(["python -m", __spec__.name, *sys.argv[1:]]),
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "models": {},
    }
    for name in args.models.split(","):
        model, overrides = MODELS[name]
        torch._dynamo.reset()
        counters.clear()
        torch.manual_seed(0)
        config = cr_config(args.size, **overrides, **compiled)
        runner = build(model, config)
        train, infer = steps(model, runner, config, train_batch_size(config.device))
        for _ in range(2):  # compile, and reach steady state
            infer(), train()
        warm = dynamo_stats()
        row = {"infer": profiled(infer, args.repeats), "train": profiled(train, args.train_repeats)}
        after = dynamo_stats()
        row["dynamo"] = {"warm-up": warm, "while profiled": {k: after[k] - warm[k] for k in after}}
        report["models"][name] = row
        print(f"\n{name}: infer {1e3 * row['infer']['wall_s']:.1f} ms, train {1e3 * row['train']['wall_s']:.0f} ms, "
              f"dynamo {row['dynamo']}", flush=True)  # fmt: skip
        for phase in ("infer", "train"):
            groups = ", ".join(f"{g} {1e3 * s:.1f}" for g, s in row[phase]["groups_s"].items())
            print(f"  {phase} ms: {groups}")
            print("    top: " + ", ".join(f"{op} {1e3 * s:.2f}" for op, s in row[phase]["top_ops_s"].items()))
        del runner, train, infer
    Path(args.output).write_text(json.dumps(report, indent=2))
    print(f"\nwrote {args.output}")


if __name__ == "__main__":
    main()
