"""The GPU check: CR against π0.5 at π0.5 size in bfloat16 on one CUDA card, in ~8 minutes.

    python -m benchmarks.gpu_check                                 # π0.5 size, cuda (one 80 GB card)
    python -m benchmarks.gpu_check --size tiny --device cpu        # what the test suite runs

Random init (nothing downloaded: π0.5's architecture, random tokens and images), 3 cameras. Each
part appends to --output (JSON) as soon as it is measured, so a run stopped by its budget keeps
what it measured:
1. `training`: the peak of one training step (after a warm-up step: AdamW state and the teacher
   exist) for full fine-tune, expert only and LoRA r=16 at batch 8, CR and π0.5, beside
   memory_cr.py's count for the same cell (benchmarks/results/memory.json, counted on meta
   tensors when the file lacks it). On CUDA the peak is `torch.cuda.max_memory_allocated`; on a
   CPU it is memory_cr's `LiveBytes` count.
2. `teacher`: that CR's bfloat16 EMA teacher moves on the device: over the measured full
   fine-tune step, the teacher's value w + r (weight plus residual) of every trained tensor
   against e + (1 - gamma)(theta - e) computed in float32 from the step's own e and theta.
3. `inference`: the median latency of `select_action` computing a chunk (batch 1, 10 Euler
   steps; `chunks_per_call` checks that each timed call computed exactly one),
   CR / π0.5, eager and compiled (`compile_model=true`, `--compile-mode`; the first call
   compiles and is not timed).
"""

import argparse
import gc
import json
import statistics
import sys
import time
from pathlib import Path

import torch

from benchmarks.cost_cr import sync
from benchmarks.grid import RESULTS_DIR
from benchmarks.memory_cr import (
    INFERENCE,
    MODELS,
    RECIPES,
    build,
    counted_step,
    inference_call,
    measure,
    training_step,
)

MEMORY = RESULTS_DIR / "memory.json"
GIB = 2**30


def record(output: Path, report: dict) -> None:
    output.parent.mkdir(parents=True, exist_ok=True)
    output.write_text(json.dumps(report, indent=2))


def estimate(size: str, recipe: str, batch: int, model: str) -> float:
    """memory_cr.py's meta count of the cell's peak, in bytes: from MEMORY, else counted now."""
    rows = json.loads(MEMORY.read_text())["rows"] if MEMORY.exists() else []
    for row in rows:
        if row["cell"] == [size, recipe, batch, model, True]:
            return row["peak_bytes"]
    return measure(size, recipe, batch, model, meta=True)["peak_bytes"]


def ema_values(ema) -> dict[str, torch.Tensor]:
    """The teacher's EMA e of every trained tensor in float32: its weight plus its bf16 residual."""
    return {
        name: target.float() + ema.residuals[name].float()
        if name in ema.residuals
        else target.to(torch.float32, copy=True)
        for name, (target, _) in ema.pairs.items()
    }


def teacher_moves(policy, before: dict[str, torch.Tensor]) -> dict:
    """After a step: how far the teacher moved, and its error against the EMA formula."""
    ema = policy.teacher.ema
    after = ema_values(ema)
    weight = 1.0 - policy.config.ema_decay
    moved = error = 0.0
    for name, (_, student) in ema.pairs.items():
        expected = before[name].lerp(student.float(), weight)
        moved = max(moved, (after[name] - before[name]).abs().max().item())
        error = max(error, (after[name] - expected).abs().max().item())
    dtypes = sorted({str(target.dtype) for target, _ in ema.pairs.values()})
    return {
        "max_move": moved,
        "max_error": error,
        "dtypes": dtypes,
        "moves": moved > 0 and error <= 1e-3 * moved,
    }


def free(device: str) -> None:
    """Drop the previous cell's model (CR's teacher holds reference cycles) before the next."""
    gc.collect()
    if device == "cuda":
        torch.cuda.empty_cache()


def training_peak(model: str, size: str, recipe: str, batch: int, device: str) -> tuple[dict, dict | None]:
    free(device)
    runner, module, config = build(model, size, recipe, device)
    data, step = training_step(model, runner, config, batch)
    step()  # warm-up: AdamW state, CR's teacher
    before = ema_values(module.teacher.ema) if model == "cr" and recipe == "full fine-tune" else None
    if device == "cuda":
        sync(device)
        torch.cuda.reset_peak_memory_stats()
        step()
        sync(device)
        peak = torch.cuda.max_memory_allocated()
    else:
        _, peak = counted_step(runner, module, data, step)
    teacher = None if before is None else teacher_moves(module, before)
    return {"peak_bytes": peak, "estimate_bytes": estimate(size, recipe, batch, model)}, teacher


def latency(
    model: str, size: str, device: str, compile_mode: str | None, repeats: int
) -> tuple[float, float]:
    """Median seconds of one select_action computing a chunk, eager or compiled, and the chunks
    sampled per call (1 when each timed call computed exactly one chunk, none from a queue)."""
    compiled = {} if compile_mode is None else {"compile_model": True, "compile_mode": compile_mode}
    free(device)
    runner, module, config = build(model, size, INFERENCE, device, **compiled)
    _, call = inference_call(model, runner, config)
    owner, name = (runner, "sample_actions") if model == "pi05" else (module, "_sample_actions")
    sample, sampled = getattr(owner, name), []  # counted around the (compiled) sampler
    setattr(owner, name, lambda *args, **kwargs: sampled.append(1) or sample(*args, **kwargs))
    times = []
    for _ in range(repeats + 1):  # the first call compiles (and warms up): not timed
        if model == "cr":
            module.reset()  # select_action then computes a new chunk
        sync(device)
        start = time.perf_counter()
        call()
        sync(device)
        times.append(time.perf_counter() - start)
    return statistics.median(times[1:]), len(sampled) / len(times)


def main():
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--size", default="full", choices=("tiny", "bench", "full"))
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=10, help="timed inference calls per cell")
    parser.add_argument("--compile-mode", default="default", help="'none' skips the compiled latencies")
    parser.add_argument("--output", default=str(RESULTS_DIR / "gpu_check.json"))
    args = parser.parse_args()
    if args.device == "cuda" and not torch.cuda.is_available():
        parser.error(
            "--device=cuda: no CUDA device here; run with --size tiny --device cpu to check the script"
        )
    output = Path(args.output)
    card = torch.cuda.get_device_name() if args.device == "cuda" else "cpu"
    report = {"command": " ".join(["python -m benchmarks.gpu_check", *sys.argv[1:]]), "device": card,
              "size": args.size, "torch": torch.__version__, "training": {}, "inference": {}}  # fmt: skip
    torch.manual_seed(0)
    for recipe in RECIPES:
        for model in MODELS:
            row, teacher = training_peak(model, args.size, recipe, args.batch, args.device)
            report["training"][f"{recipe} / {model}"] = row
            if teacher is not None:
                report["teacher"] = teacher
            record(output, report)
            print(f"{recipe:<16}{model:>6}: peak {row['peak_bytes'] / GIB:.2f} GiB, memory_cr "
                  f"{row['estimate_bytes'] / GIB:.2f} GiB", flush=True)  # fmt: skip
    print(f"teacher: {report['teacher']}", flush=True)
    modes = [None] + ([] if args.compile_mode == "none" else [args.compile_mode])
    for mode in modes:
        label = "eager" if mode is None else f"compiled ({mode})"
        measured = {model: latency(model, args.size, args.device, mode, args.repeats) for model in MODELS}
        seconds = {model: s for model, (s, _) in measured.items()}
        chunks = {model: n for model, (_, n) in measured.items()}
        report["inference"][label] = seconds | {
            "cr/pi05": seconds["cr"] / seconds["pi05"],
            "chunks_per_call": chunks,
        }
        record(output, report)
        print(f"inference {label}: " + ", ".join(f"{m} {1e3 * s:.1f} ms" for m, s in seconds.items())
              + f", CR / π0.5 {seconds['cr'] / seconds['pi05']:.3f}", flush=True)  # fmt: skip
    print(f"wrote {output}")


if __name__ == "__main__":
    main()
