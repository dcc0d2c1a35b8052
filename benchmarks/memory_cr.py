"""Peak memory of one training step and of one inference call, CR against LeRobot's π0.5 at the
same dims, counted exactly.

    python -m benchmarks.memory_cr            # bench (real tensors) + π0.5 size (estimated), ~35 min on a busy 2-core machine

A step is what lerobot-train runs: forward, backward, gradient clipping, AdamW (foreach, as on
a GPU), zero_grad and CR's `update()` (the EMA teacher), after one warm-up step so that the
optimizer state and the teacher exist. Memory is counted by `LiveBytes`, a TorchDispatchMode that
follows every tensor storage an op returns (a weakref per storage): `start` is what
lives when the step begins (weights, teacher, EMA residuals, AdamW state, batch), `peak` the
most that lives at once. On real CPU tensors the count is exact; on
meta tensors the same count needs no memory and estimates the π0.5 sizes (a meta tensor's
`.item()` reads 0). The bench rows are counted both ways, which validates the estimator.
Allocator rounding and the CUDA context are not included: on a card, leave ~10 %.

Recipes: full fine-tune, the small-card recipe (`train_expert_only` + `freeze_vision_encoder`) and
LoRA r=16 (`--peft.method_type=LORA --peft.r=16`: π0.5's targets on both, CR's thought interface
trained in full), all with `gradient_checkpointing=true`, at batch 8 and 32; bench size (3 cameras × 256 image
tokens, 200 text tokens, widths a CPU runs) in float32, π0.5 size in bfloat16.
Inference (`INFERENCE`): one `select_action` that computes a chunk (CR's thoughts and 10 Euler
steps; π0.5's image preprocessing and `sample_actions`, what its `select_action` runs), batch 1,
3 cameras, no gradients; `start` is the weights, buffers and the observation. Its π0.5-size rows
say whether a 12 GB card (the paper's RTX 5070) holds it beside the CUDA context (`CUDA_CONTEXT_GIB`).
Writes the table to stdout and everything to --output (JSON).
"""

import argparse
import functools
import json
import math
import weakref
from pathlib import Path

import torch
from peft import LoraConfig
from torch.nn.functional import pad
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_map_only
from torch.utils.weak import WeakIdKeyDictionary

from benchmarks.cost_cr import CRRunner, Pi05Baseline, cr_config, make_batch
from benchmarks.grid import RESULTS_DIR, write_section
from lerobot_policy_cr.adapters import add_adapter, default_targets
from lerobot_policy_cr.modeling_cr import CRModel

RECIPES = {
    "full fine-tune": dict(gradient_checkpointing=True),
    "expert only": dict(gradient_checkpointing=True, train_expert_only=True, freeze_vision_encoder=True),
    "LoRA r=16": dict(gradient_checkpointing=True, pretrained_path="lerobot/pi05_base"),
}
LORA_RANK = 16
BATCHES = (8, 32)
INFERENCE = "inference"
DEPLOY_CARD_GIB = 12  # the paper's RTX 5070
# What the CUDA context takes before any tensor (driver, kernels, cuBLAS/cuDNN workspaces): ~0.5 GiB
# with CUDA's lazy module loading (the default since CUDA 11.7), over 1 GiB without; 1 GiB kept.
CUDA_CONTEXT_GIB = 1.0
MODELS = ("pi05", "cr")
MODEL_NAMES = {"pi05": "π0.5", "cr": "CR"}
CARDS_GIB = (24, 40, 80)
USABLE = 0.9  # of a card, for the CUDA context, allocator rounding and fragmentation
GIB = 2**30


class MetaItems(TorchDispatchMode):
    """`.item()` on a meta tensor (the vocabulary check, logged losses) cannot read a value: 0."""

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if func is torch.ops.aten._local_scalar_dense.default and args[0].is_meta:
            return 0
        return func(*args, **(kwargs or {}))


class LiveBytes(MetaItems):
    """The bytes of every live tensor storage, and their peak.

    Each storage is counted once, from the op that returns it until it is freed (a weakref
    callback); tensors alive before the mode starts count once `track` is called on them.
    (PyTorch's MemTracker counts the same way but refuses a module called twice in a step, as
    the vision tower is, once per camera.)
    """

    def __init__(self):
        super().__init__()
        self.storages = WeakIdKeyDictionary()
        self.current = self.peak = 0

    def track(self, tensor: torch.Tensor) -> None:
        storage = tensor.untyped_storage()
        if storage in self.storages:
            return
        size = storage.nbytes()
        self.storages[storage] = weakref.ref(storage, functools.partial(self._free, size))
        self.current += size
        self.peak = max(self.peak, self.current)

    def _free(self, size: int, _) -> None:
        self.current -= size

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = super().__torch_dispatch__(func, types, args, kwargs)
        tree_map_only(torch.Tensor, self.track, out)
        return out


def build(model: str, size: str, recipe: str, device: str, **overrides):
    """A runner on `device` (meta: counted, no memory) whose `train_step` is one lerobot-train
    step, its AdamW foreach as on a GPU (none for `INFERENCE`); `overrides` are config fields."""
    settings = RECIPES.get(recipe, {}) | overrides
    config = cr_config(size, **settings)  # bfloat16 at the π0.5 sizes, float32 below
    config.device = device
    with torch.device(config.device):
        runner = Pi05Baseline(config) if model == "pi05" else CRRunner(config)
    module = runner.model if model == "pi05" else runner.policy
    if recipe.startswith("LoRA"):  # as lerobot-train --peft.method_type=LORA --peft.r=16 wraps each
        if model == "pi05":
            add_adapter(module, LoraConfig(r=LORA_RANK, **default_targets(use_thoughts=False)))
        else:
            module.wrap_with_peft(peft_cli_overrides={"r": LORA_RANK})
    if model == "cr":  # the policy's step counter and noise stream are read on the CPU
        module.training_step = torch.zeros((), dtype=torch.long)
        module.rng_state = torch.Generator().manual_seed(0).get_state()
    if recipe != INFERENCE:
        trained = [p for p in module.parameters() if p.requires_grad]
        runner.optimizer = torch.optim.AdamW(trained, lr=1e-5, foreach=True)
    return runner, module, config


def training_step(model: str, runner, config, batch_size: int):
    """The batch and one step on it; π0.5's includes its image preprocessing, as CR's does."""
    batch = make_batch(config, batch_size)
    if model == "cr":
        return batch, lambda: runner.train_step(batch)

    def step():
        actions = pad(batch["action"], (0, config.max_action_dim - batch["action"].shape[-1]))
        runner.train_step(runner.inputs(batch), actions)

    return batch, step


def inference_call(model: str, runner, config):
    """The observation and one `select_action` that computes a chunk, without gradients."""
    batch = {k: v for k, v in make_batch(config, 1).items() if not k.startswith("action")}
    if model == "cr":
        runner.policy.eval()
        return batch, torch.no_grad()(lambda: runner.policy.select_action(batch))

    @torch.no_grad()
    def call():
        runner.infer(runner.inputs(batch))

    return batch, call


def measure_inference(size: str, model: str, meta: bool) -> dict:
    runner, module, config = build(model, size, INFERENCE, "meta" if meta else "cpu")
    batch, call = inference_call(model, runner, config)
    counter = LiveBytes()
    for tensor in (*module.parameters(), *module.buffers(), *batch.values()):
        counter.track(tensor)
    start = counter.current
    with counter:
        call()
    return {"start_bytes": start, "peak_bytes": counter.peak, "step_bytes": counter.peak - start}


def counted_step(runner, module, batch: dict, train) -> tuple[int, int]:
    """(start, peak) live bytes of one `train()`: what lives before it (weights, buffers, AdamW
    state, the EMA residuals, the batch) counts from the start."""
    teacher = getattr(module, "teacher", None)  # CR's, once it trains; π0.5 has none
    residuals = list(teacher.ema.residuals.values()) if teacher is not None else []
    state = [
        t for group in runner.optimizer.state.values() for t in group.values() if isinstance(t, torch.Tensor)
    ]
    counter = LiveBytes()
    for tensor in (*module.parameters(), *module.buffers(), *state, *residuals, *batch.values()):
        counter.track(tensor)
    start = counter.current
    with counter:
        train()
    return start, counter.peak


def measure(size: str, recipe: str, batch_size: int, model: str, meta: bool) -> dict:
    if recipe == INFERENCE:
        return measure_inference(size, model, meta)
    runner, module, config = build(model, size, recipe, "meta" if meta else "cpu")
    batch, train = training_step(model, runner, config, batch_size)
    with MetaItems():  # warm-up: AdamW state, CR's teacher
        train()
    start, peak = counted_step(runner, module, batch, train)
    teacher = getattr(module, "teacher", None)
    teacher_bytes = 0  # what the EMA teacher adds: its own (trained) weights and the bf16 residuals
    if teacher is not None:
        tensors = teacher.checkpoint_state().values()  # its trained weights and the residuals
        teacher_bytes = sum(t.numel() * t.element_size() for t in tensors)
    return {
        "start_bytes": start,
        "peak_bytes": peak,
        "step_bytes": peak - start,
        "teacher_bytes": teacher_bytes,
    }


def cells() -> list[tuple[str, str, int, str, bool]]:
    """(size, recipe, batch, model, meta): bench counted for real and on meta, π0.5 size on meta,
    plus bench batch 4 (issue 11's goal) and inference at batch 1."""
    out = [("bench", "full fine-tune", 4, model, False) for model in MODELS]
    out += [
        (size, INFERENCE, 1, model, meta)
        for size, meta in (("bench", False), ("bench", True), ("full", True))
        for model in MODELS
    ]
    for size in ("bench", "full"):
        for recipe in RECIPES:
            for batch in BATCHES:
                for meta in (False, True) if size == "bench" else (True,):
                    out += [(size, recipe, batch, model, meta) for model in MODELS]
    return out


def largest_batch(peaks: dict[int, float], card_gib: int) -> int:
    """Peak is linear in the batch (weights + per-sample activations): the largest batch whose
    peak fits USABLE of the card, from the peaks at two batch sizes."""
    (b1, p1), (b2, p2) = sorted(peaks.items())
    per_sample = (p2 - p1) / (b2 - b1)
    return max(0, math.floor((USABLE * card_gib * GIB - (p1 - per_sample * b1)) / per_sample))


def main():
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--output", default=str(RESULTS_DIR / "memory.json"))
    parser.add_argument("--fresh", action="store_true", help="recount every cell (default: reuse --output's)")
    args = parser.parse_args()
    output = Path(args.output)
    previous = {} if args.fresh or not output.exists() else json.loads(output.read_text())
    rows = {tuple(r["cell"]): r for r in previous.get("rows", [])}
    print(f"{'size':<6}{'recipe':<16}{'batch':>6}{'model':>6}{'start':>10}{'peak':>10}{'step':>10}  MiB")
    for cell in cells():
        if cell not in rows:
            rows[cell] = {"cell": list(cell), **measure(*cell)}
            output.parent.mkdir(parents=True, exist_ok=True)  # a stopped run continues from here
            output.write_text(json.dumps({"rows": list(rows.values())}, indent=2))
        size, recipe, batch, model, meta = cell
        row = rows[cell]
        counts = "".join(f"{row[k] / 2**20:>10.1f}" for k in ("start_bytes", "peak_bytes", "step_bytes"))
        print(f"{size:<6}{recipe:<16}{batch:>6}{model:>6}{counts}" + ("  meta" if meta else ""), flush=True)
    report = summary(rows)
    print(report["text"])
    output.write_text(
        json.dumps(
            {"command": "python -m benchmarks.memory_cr", "rows": list(rows.values()), **report}, indent=2
        )
    )
    write_section(Path(__file__).with_name("README.md"), "memory", report["table_markdown"])
    write_section(Path(__file__).with_name("README.md"), "inference_memory", report["inference_markdown"])
    print(f"\nwrote {output} and the table of benchmarks/README.md")


def summary(rows: dict[tuple, dict]) -> dict:
    """The estimator check, the bench ratios, the π0.5-size table (markdown) and the goals."""
    text = ["\nestimator check, bench: meta count / real count of the peak"]
    for (size, recipe, batch, model, meta), row in rows.items():
        if size == "bench" and meta:
            real = rows[(size, recipe, batch, model, False)]
            text.append(
                f"  {recipe:<16} batch {batch:>2} {model:<5} {row['peak_bytes'] / real['peak_bytes']:.4f}"
            )
    text.append(
        "\nbench (real): step memory above the start, CR / π0.5 (issue 11's goal, full fine-tune at batch 4: <= 1.3)"
    )
    for (size, recipe, batch, model, meta), row in rows.items():
        if size == "bench" and not meta and model == "cr":
            pi05 = rows[(size, recipe, batch, "pi05", meta)]
            text.append(f"  {recipe:<16} batch {batch:>2}: {row['step_bytes'] / pi05['step_bytes']:.2f}")
    lines = [
        "| recipe | model | peak, batch 8 | peak, batch 32 | "
        + " | ".join(f"{c} GB" for c in CARDS_GIB)
        + " |"
    ]
    lines.append("|---" * (4 + len(CARDS_GIB)) + "|")
    largest = {}
    for recipe in RECIPES:
        for model in MODELS:
            peaks = {b: rows[("full", recipe, b, model, True)]["peak_bytes"] for b in BATCHES}
            largest[f"{recipe} / {model}"] = fits = [largest_batch(peaks, card) for card in CARDS_GIB]
            cells_ = [f"{peaks[b] / GIB:.1f} GiB" for b in BATCHES] + [str(n) for n in fits]
            lines.append(f"| {recipe} | {MODEL_NAMES[model]} | " + " | ".join(cells_) + " |")
    text.append(
        f"\nπ0.5 size, bfloat16, estimated; the largest batch whose peak fits {USABLE:.0%} of a card:"
    )
    text += lines
    for recipe in RECIPES:
        cr, pi05 = rows[("full", recipe, 32, "cr", True)], rows[("full", recipe, 32, "pi05", True)]
        goal = 1.1 * pi05["peak_bytes"] + cr["teacher_bytes"]
        text.append(
            f"goal ({recipe}, batch 32): CR {cr['peak_bytes'] / GIB:.1f} GiB <= 1.1 × π0.5 {pi05['peak_bytes'] / GIB:.1f}"
            f" + teacher and EMA residuals {cr['teacher_bytes'] / GIB:.1f} = {goal / GIB:.1f} GiB: "
            + ("met" if cr["peak_bytes"] <= goal else "NOT met")
        )
    inference = inference_table(rows)
    text += ["", inference]
    return {
        "text": "\n".join(text),
        "table_markdown": "\n".join(lines),
        "inference_markdown": inference,
        "largest_batch": largest,
    }


def lm_head_bytes(size: str) -> int:
    """Both language-model heads at `size`: weights no inference reads (CR's and π0.5's alike)."""
    with torch.device("meta"):
        model = CRModel(cr_config(size, device="cpu"))
    heads = (model.paligemma_with_expert.paligemma.lm_head, model.paligemma_with_expert.gemma_expert.lm_head)
    return sum(p.numel() * p.element_size() for head in heads for p in head.parameters())


def inference_table(rows: dict[tuple, dict]) -> str:
    """One select_action at π0.5 size in bfloat16 (batch 1, 3 cameras) against the deployment card."""
    free = DEPLOY_CARD_GIB * 1e9 / GIB - CUDA_CONTEXT_GIB  # a "12 GB" card holds 12e9 bytes
    header = (
        "| π0.5 size, bfloat16, batch 1, 3 cameras | weights and observation | peak of one select_action | "
        f"{DEPLOY_CARD_GIB} GB card, {CUDA_CONTEXT_GIB:.0f} GiB kept for the CUDA context |"
    )
    lines = [header, "|---|---|---|---|"]
    for model in MODELS:
        row = rows[("full", INFERENCE, 1, model, True)]
        peak = row["peak_bytes"] / GIB
        verdict = (
            f"fits, {free - peak:.1f} GiB to spare"
            if peak <= free
            else f"does not fit by {peak - free:.1f} GiB"
        )
        lines.append(
            f"| {MODEL_NAMES[model]} | {row['start_bytes'] / GIB:.2f} GiB | {peak:.2f} GiB | {verdict} |"
        )
    lines.append(
        f"| of which the two language-model heads (no inference reads them) | {lm_head_bytes('full') / GIB:.2f} GiB | | |"
    )
    return "\n".join(lines)


if __name__ == "__main__":
    main()
