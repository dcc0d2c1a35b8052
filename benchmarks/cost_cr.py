"""CR's cost over π0.5, measured side by side in one run, on one device, at the same dims.

    python -m benchmarks.cost_cr                     # tiny + bench on CPU, with the scaling grid
    python -m benchmarks.cost_cr --sizes full        # π0.5 sizes in bf16 on a GPU
    python -m benchmarks.cost_cr --passes            # + time per Gemma pass (prefix, thoughts, Euler)
    python -m benchmarks.cost_cr --compile --sizes bench   # compiled CR / compiled π0.5, beside eager
    python -m benchmarks.cost_cr --compile --sizes bench --gradient-checkpointing \
        --output benchmarks/results/compile_checkpointing.json     # the same, checkpointed

Figures (median over --repeats after --warmup; on CPU the ratios are medians of ratios of
models timed in the same round): `infer_s`, `predict_action_chunk` at batch 1
with 3 cameras and 10 Euler steps; `train_s`, forward + backward + gradient clipping + AdamW step (+
`update()` for CR), batch 4 on CPU / 8 on GPU; `peak_mib`, CUDA max_memory_allocated on GPU, the peak RSS
of a fresh process doing the same training steps on CPU. Ratios are CR / π0.5.

The π0.5 baseline is LeRobot's own code: `PI05Pytorch.forward` (its joint training pass) and
`PI05Pytorch.sample_actions`. At the π0.5 sizes it is a `PI05Pytorch`; the small sizes are
not known to `get_gemma_config`, so there the same two methods run on a `CRModel` built with
use_thoughts=false and use_chunk_causal_mask=false, whose modules are exactly π0.5's (the
tests check key and shape parity at the π0.5 sizes).
With `--compile` both models run eager and compiled (`compile_model=true`: CR's training pass,
teacher pass and sampler; π0.5's `forward` and `sample_actions` wrapped as LeRobot's `PI05Pytorch`
wraps them, both traced by `compiling.compiled`), inference at batch 1 and a training step,
each pair timed in turns; the first call compiles. It does so in each of the three fine-tuning recipes (`RECIPES`: full, expert-only with
`train_expert_only=true`, LoRA at LeRobot's default targets and rank), both models alike.
Writes the table to stdout and everything to --output (JSON, default results/benchmark.json,
results/compile.json with --compile).
"""

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch
from lerobot.configs.default import PeftConfig
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.pi05.configuration_pi05 import PI05Config
from lerobot.policies.pi05.modeling_pi05 import PaliGemmaWithExpertModel, PI05Policy, PI05Pytorch

from benchmarks.grid import RESULTS_DIR, ROOT
from lerobot_policy_cr import CRConfig
from lerobot_policy_cr.adapters import add_adapter, default_targets
from lerobot_policy_cr.compiling import compiled
from lerobot_policy_cr.modeling_cr import CRModel, CRPolicy

SIZES = {  # variant, image px, prompt tokens
    "tiny": ("gemma_tiny", 32, 48),
    "bench": ("gemma_bench", 224, 200),
    "full": ("gemma_2b", 224, 200),
}
STATE_DIM, ACTION_DIM = 8, 7
MODELS = ("pi05", "cr", "cr_no_verify")
RECIPES = {  # name: (config fields, LoRA adapter): the three ways users fine-tune
    "full": ({}, False),
    "expert_only": ({"train_expert_only": True}, False),
    "lora": ({}, True),
}


def cr_config(size: str, cameras: int = 3, horizon: int = 16, slots: int = 2, **overrides) -> CRConfig:
    variant, pixels, tokens = SIZES[size]
    full = size == "full"
    settings = dict(
        paligemma_variant=variant,
        action_expert_variant="gemma_300m" if full else variant,
        dtype="bfloat16" if full else "float32",
        device="cuda" if full else "cpu",
        image_resolution=(pixels, pixels),
        tokenizer_max_length=tokens,
        chunk_size=horizon,
        n_action_steps=horizon,
        action_chunk_len=4 if horizon % 4 == 0 else 5,  # H = 50: K = 10 chunks of 5
        num_thought_slots=max(slots, 1),
        use_thoughts=slots > 0,
        thought_curriculum_steps=(0, 0),
        input_features={
            **{
                f"observation.images.cam{i}": PolicyFeature(FeatureType.VISUAL, (3, pixels, pixels))
                for i in range(cameras)
            },
            "observation.state": PolicyFeature(FeatureType.STATE, (STATE_DIM,)),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))},
    )
    settings.update(overrides)
    return CRConfig(**settings)


def clip_and_step(optimizer: torch.optim.Optimizer) -> None:
    """What lerobot-train does after backward: clip the gradient norm to π0.5's 1.0, then step."""
    params = [p for group in optimizer.param_groups for p in group["params"]]
    torch.nn.utils.clip_grad_norm_(params, PI05Config.optimizer_grad_clip_norm)
    optimizer.step()


class Pi05Baseline:
    """π0.5's training pass and sampler (LeRobot's code) at the size of `config`."""

    def __init__(self, config: CRConfig):
        self.config = config  # with `parameters`, what PI05Policy._preprocess_images reads
        if config.paligemma_variant == "gemma_2b":
            pi05 = PI05Config(
                chunk_size=config.chunk_size,
                n_action_steps=config.chunk_size,
                dtype=config.dtype,
                freeze_vision_encoder=config.freeze_vision_encoder,
                train_expert_only=config.train_expert_only,
            )
            self.model = PI05Pytorch(pi05)
        else:
            # device: the model is moved below (the config cannot name "meta")
            action_only = {"use_thoughts": False, "use_chunk_causal_mask": False, "device": "cpu"}
            self.model = CRModel(CRConfig(**{**vars(config), **action_only}))
        if config.gradient_checkpointing:  # what PI05Policy does: π0.5's own switch, not CR's
            PI05Pytorch.gradient_checkpointing_enable(self.model)
        self.model.to(config.device)
        self.forward = PI05Pytorch.forward.__get__(self.model)
        self.sample_actions = PI05Pytorch.sample_actions.__get__(self.model)
        if config.compile_model:  # what PI05Pytorch.__init__ does with compile_model=true, traced as
            # CR's passes are (`compiled`): checkpointed, LeRobot's π0.5 graph-breaks in its image embedding
            torch.set_float32_matmul_precision("high")
            self.forward = compiled(self.forward, config.compile_mode)
            self.sample_actions = compiled(self.sample_actions, config.compile_mode)
        self.optimizer = torch.optim.AdamW([p for p in self.model.parameters() if p.requires_grad], lr=1e-5)

    def inputs(self, batch: dict) -> tuple:
        """What `forward` and `sample_actions` take from a batch: the images and their masks (π0.5's
        own image preprocessing, as PI05Policy runs it) and the prompt's tokens and mask."""
        images, masks = PI05Policy._preprocess_images(self, batch)
        language = batch["observation.language.tokens"], batch["observation.language.attention_mask"]
        return images, masks, *language

    def add_lora(self) -> None:
        """π0.5's default LoRA targets at LeRobot's default rank, the rest frozen."""
        from peft import LoraConfig

        add_adapter(self.model, LoraConfig(**default_targets(use_thoughts=False), r=PeftConfig.r))
        self.optimizer = torch.optim.AdamW([p for p in self.model.parameters() if p.requires_grad], lr=1e-5)

    def train_step(self, inputs, actions):
        self.model.train()  # as lerobot-train; PI05Policy.predict_action_chunk sets eval()
        noise = self.model.sample_noise(actions.shape, actions.device)
        time_ = self.model.sample_time(actions.shape[0], actions.device)
        losses = self.forward(*inputs, actions, noise, time_)
        losses[..., :ACTION_DIM].mean().backward()
        clip_and_step(self.optimizer)
        self.optimizer.zero_grad(set_to_none=True)

    @torch.no_grad()
    def infer(self, inputs):
        self.model.eval()
        return self.sample_actions(*inputs)

    def parameters(self):
        return self.model.parameters()


class CRRunner:
    def __init__(self, config: CRConfig):
        self.policy = CRPolicy(config)
        self.optimizer = torch.optim.AdamW(
            [p for p in self.policy.get_optim_params() if p.requires_grad], lr=1e-5
        )

    def add_lora(self) -> None:
        """What `lerobot-train --peft.method_type=LORA` does: CR's default targets, LeRobot's rank."""
        self.policy.config.pretrained_path = "random weights"  # PEFT refuses a run from scratch
        self.policy.wrap_with_peft(peft_cli_overrides={"r": PeftConfig.r})
        self.optimizer = torch.optim.AdamW(
            [p for p in self.policy.get_optim_params() if p.requires_grad], lr=1e-5
        )

    def train_step(self, batch):
        self.policy.train()
        loss, _ = self.policy(batch)
        loss.backward()
        clip_and_step(self.optimizer)
        self.optimizer.zero_grad(set_to_none=True)
        self.policy.update()

    def infer(self, batch):
        return self.policy.predict_action_chunk(batch)


def make_batch(config: CRConfig, batch_size: int) -> dict:
    device = config.device
    pixels = config.image_resolution[0]
    batch = {key: torch.rand(batch_size, 3, pixels, pixels, device=device) for key in config.image_features}
    length = config.tokenizer_max_length
    return batch | {
        "observation.state": torch.rand(batch_size, STATE_DIM, device=device),
        "observation.language.tokens": torch.randint(4, 800, (batch_size, length), device=device),
        "observation.language.attention_mask": torch.ones(
            batch_size, length, dtype=torch.bool, device=device
        ),
        "action": torch.randn(batch_size, config.chunk_size, ACTION_DIM, device=device),
        "action_is_pad": torch.zeros(batch_size, config.chunk_size, dtype=torch.bool, device=device),
    }


def build(model: str, config: CRConfig, lora: bool = False):
    if model == "pi05":
        runner = Pi05Baseline(config)
    else:
        runner = CRRunner(CRConfig(**{**vars(config), "use_self_verification": model == "cr"}))
    if lora:
        runner.add_lora()
    return runner


def sync(device):
    if device == "cuda":
        torch.cuda.synchronize()


def interleaved_times(closures: dict, warmup: int, repeats: int, device: str) -> dict[str, list[float]]:
    """Seconds of each closure per round, timed in turns (A B C, B C A, ...) so that drift of a
    shared 2-core machine hits every model alike."""
    for _ in range(warmup):
        for fn in closures.values():
            fn()
    names = list(closures)
    times = {name: [] for name in names}
    for r in range(repeats):
        for name in names[r % len(names) :] + names[: r % len(names)]:
            sync(device)
            start = time.perf_counter()
            closures[name]()
            sync(device)
            times[name].append(time.perf_counter() - start)
    return times


def train_batch_size(device: str) -> int:
    return 8 if device == "cuda" else 4


def steps(model: str, runner, config: CRConfig, train_batch: int):
    """The two timed closures of one model: a training step and one inference call."""
    train = make_batch(config, train_batch)
    infer = make_batch(config, 1)
    if model == "pi05":
        train_inputs, infer_inputs = runner.inputs(train), runner.inputs(infer)
        actions = runner.model.action_in_proj.weight.new_zeros(
            train_batch, config.chunk_size, config.max_action_dim
        )
        actions[..., :ACTION_DIM] = train["action"]
        return (lambda: runner.train_step(train_inputs, actions)), (lambda: runner.infer(infer_inputs))
    return (lambda: runner.train_step(train)), (lambda: runner.infer(infer))


def measure(configs: dict[str, tuple[str, CRConfig]], args, lora: bool = False) -> dict[str, dict]:
    """infer_s and train_s (medians) of each named (model, config), the first being π0.5; every
    model with a LoRA adapter when `lora`.

    On CPU all models are timed in turns, and `infer_ratio` / `train_ratio` are the medians
    over rounds of each round's model / π0.5 ratio: a pair timed seconds apart shares the
    machine's state, which drifts by more than the 5 % to resolve over a whole run. On a GPU
    (π0.5 sizes: one model in memory at a time) the ratios are of the medians, and peak_mib is
    measured too.
    """
    device = next(iter(configs.values()))[1].device
    train_batch = train_batch_size(device)
    if device == "cuda":
        rows = {}
        for name, (model, config) in configs.items():
            torch.cuda.empty_cache()
            torch.cuda.reset_peak_memory_stats()
            train, infer = steps(model, build(model, config, lora), config, train_batch)
            rows[name] = {
                "infer_s": statistics.median(interleaved_times({name: infer}, args.warmup, args.repeats, device)[name]),
                "train_s": statistics.median(interleaved_times({name: train}, args.warmup, args.train_repeats, device)[name]),
                "peak_mib": torch.cuda.max_memory_allocated() / 2**20,
            }  # fmt: skip
            del train, infer  # the closures hold the model: free it before the next is built
        base = next(iter(rows.values()))
        for row in rows.values():
            row |= {
                "infer_ratio": row["infer_s"] / base["infer_s"],
                "train_ratio": row["train_s"] / base["train_s"],
            }
        return rows
    closures = {
        name: steps(model, build(model, config, lora), config, train_batch)
        for name, (model, config) in configs.items()
    }
    infer = interleaved_times({n: c[1] for n, c in closures.items()}, args.warmup, args.repeats, device)
    train = interleaved_times({n: c[0] for n, c in closures.items()}, args.warmup, args.train_repeats, device)
    baseline = next(iter(configs))

    def paired(times: dict[str, list[float]], name: str) -> float:
        return statistics.median(a / b for a, b in zip(times[name], times[baseline], strict=True))

    return {
        name: {
            "infer_s": statistics.median(infer[name]),
            "train_s": statistics.median(train[name]),
            "infer_ratio": paired(infer, name),
            "train_ratio": paired(train, name),
        }
        for name in configs
    }


def cpu_peak_rss(model: str, size: str, args, point: dict | None = None) -> float:
    """Peak RSS (MiB) of a fresh process that builds `model` and runs training steps."""
    probe = json.dumps(
        {"model": model, "size": size, "point": point or {}, "steps": args.warmup + args.train_repeats}
    )
    # glibc then maps large blocks and returns them when freed, so RSS follows live memory
    # (repeatable to 0.1 MiB; with its default arenas the peak varies by +-50 MiB run to run).
    env = {**os.environ, "MALLOC_MMAP_THRESHOLD_": "65536", "MALLOC_ARENA_MAX": "1"}
    out = subprocess.run(
        [sys.executable, "-m", __spec__.name, "--rss-probe", probe],
        capture_output=True, text=True, check=True, env=env, cwd=ROOT,
    )  # fmt: skip
    return json.loads(out.stdout.strip().splitlines()[-1])["peak_mib"]


def rss_probe(spec: dict) -> None:
    config = cr_config(spec["size"], **spec["point"])
    runner = build(spec["model"], config)
    train, _ = steps(spec["model"], runner, config, train_batch_size(config.device))
    for _ in range(spec["steps"]):
        train()
    # VmHWM, not ru_maxrss: Linux carries ru_maxrss over exec from the forking parent.
    peak_kib = next(int(line.split()[1]) for line in open("/proc/self/status") if line.startswith("VmHWM"))
    print(json.dumps({"peak_mib": peak_kib / 1024}))


def weights_mib(config: CRConfig) -> float:
    """One copy of the student's weights in the teacher's dtype: the teacher's allowance."""
    with torch.device("meta"):
        model = CRModel(config)
    unique = {id(p): p for p in model.parameters()}
    return sum(p.numel() * p.element_size() for p in unique.values()) / 2**20


def switches(args) -> dict:
    """Config fields set on every model by the command line."""
    return {"gradient_checkpointing": True} if args.gradient_checkpointing else {}


def main_table(size: str, args) -> dict:
    config = cr_config(size, **switches(args))
    rows = measure({model: (model, config) for model in MODELS}, args)
    if config.device == "cpu":
        for model in MODELS:
            rows[model]["peak_mib"] = cpu_peak_rss(model, size, args, switches(args))
    allowance = weights_mib(config)
    base = rows["pi05"]
    ratios = {
        f"{model}/pi05": {
            "infer_s": rows[model]["infer_ratio"],
            "train_s": rows[model]["train_ratio"],
            "peak_mib": rows[model]["peak_mib"] / base["peak_mib"],
        }
        for model in MODELS[1:]
    }
    return {"rows": rows, "ratios": ratios, "teacher_weights_mib": allowance,
            "memory_goal_met": rows["cr"]["peak_mib"] <= base["peak_mib"] + allowance}  # fmt: skip


def scaling(size: str, args) -> list[dict]:
    """CR (full) against π0.5 as N_tau, H and the number of cameras vary around the default."""
    quick = argparse.Namespace(warmup=1, repeats=args.repeats, train_repeats=args.train_repeats)
    grid = [dict(slots=n) for n in (0, 1, 2, 4)]
    grid += [dict(horizon=h) for h in (32, 50)] + [dict(cameras=c) for c in (1, 2)]
    grid = [point | switches(args) for point in grid]
    out = []
    for point in grid:
        baseline = {k: v for k, v in point.items() if k != "slots"}
        rows = measure(
            {"pi05": ("pi05", cr_config(size, **baseline)), "cr": ("cr", cr_config(size, **point))}, quick
        )
        if "peak_mib" not in rows["cr"]:  # on CPU: a fresh process per model
            rows["cr"]["peak_mib"] = cpu_peak_rss("cr", size, quick, point)
            rows["pi05"]["peak_mib"] = cpu_peak_rss("pi05", size, quick, baseline)
        ratios = {
            "infer_s_ratio": rows["cr"]["infer_ratio"],
            "train_s_ratio": rows["cr"]["train_ratio"],
            "peak_mib_ratio": rows["cr"]["peak_mib"] / rows["pi05"]["peak_mib"],
        }
        out.append({"point": point, **rows, **ratios})
        print(
            f"  {point}: infer {ratios['infer_s_ratio']:.3f}x  train {ratios['train_s_ratio']:.3f}x  "
            f"peak {ratios['peak_mib_ratio']:.3f}x",
            flush=True,
        )
    return out


class PassCounter:
    """Times each Gemma pass, student and teacher: π0.5's calls of
    `PaliGemmaWithExpertModel.forward`, CR's of `CRModel.gemma_pass`. Both are called directly,
    which bypasses module hooks, so each instance's method is wrapped."""

    def __init__(self, root: torch.nn.Module, device: str):
        self.durations: list[float] = []
        self.device = device
        for module in root.modules():
            if isinstance(module, PaliGemmaWithExpertModel):
                module.forward = self._timed(module.forward)
            if isinstance(module, CRModel):
                module.gemma_pass = self._timed(module.gemma_pass)

    def _timed(self, forward):
        def timed(*args, **kwargs):
            sync(self.device)
            start = time.perf_counter()
            out = forward(*args, **kwargs)
            sync(self.device)
            self.durations.append(time.perf_counter() - start)
            return out

        return timed

    def run(self, fn, repeats: int) -> dict:
        """Medians over repeats: seconds of each pass in call order (`pass_s`) and of the whole call."""
        runs, total = [], []
        for _ in range(repeats):
            self.durations = []
            sync(self.device)
            start = time.perf_counter()
            fn()
            sync(self.device)
            total.append(time.perf_counter() - start)
            runs.append(self.durations)
        return {
            "pass_s": [statistics.median(t) for t in zip(*runs, strict=True)],
            "total_s": statistics.median(total),
        }


def pass_profile(size: str, args) -> dict[str, dict]:
    """Where inference time goes, pass by pass: the prefix pass, CR's thought passes, the action
    expert's Euler passes and the rest (vision tower, embeddings); and the forward Gemma passes
    of a training step (backward adds its own)."""
    config = cr_config(size, **switches(args))
    euler = config.num_inference_steps
    profile = {}
    for model in MODELS:
        runner = build(model, config)
        train, infer = steps(model, runner, config, train_batch_size(config.device))
        train(), infer()  # warm-up; builds CR's teacher, so its passes are counted too
        counter = PassCounter(runner.model if model == "pi05" else runner.policy, config.device)
        profile[model] = {
            "infer": counter.run(infer, args.repeats),
            "train": counter.run(train, args.train_repeats),
        }
        del runner, train, infer, counter  # at the π0.5 sizes one model fits at a time
        if config.device == "cuda":
            torch.cuda.empty_cache()
    header = ["passes", "prefix", "thoughts", f"{euler} Euler", "other", "total", "train passes"]
    print(f"\n{size}, inference ms: {'model':<14}" + "".join(f"{h:>13}" for h in header))
    for model, row in profile.items():
        passes, total = row["infer"]["pass_s"], row["infer"]["total_s"]
        prefix, thoughts, expert = passes[0], sum(passes[1:-euler]), sum(passes[-euler:])
        cells = [len(passes), *(1e3 * x for x in (prefix, thoughts, expert, total - sum(passes), total))]
        cells.append(len(row["train"]["pass_s"]))
        print(
            f"{'':<{len(size) + 16}}{model:<14}"
            + "".join(f"{c:>13.0f}" if isinstance(c, int) else f"{c:>13.2f}" for c in cells)
        )
    share = sum(profile["cr"]["infer"]["pass_s"][1:-euler]) / profile["pi05"]["infer"]["total_s"]
    print(f"{'':<{len(size) + 16}}CR's thought passes = {100 * share:.1f} % of π0.5's inference call")
    return profile


def compiled_table(size: str, args) -> dict:
    """CR / π0.5 in each of `RECIPES`, eager and compiled (`compile_model=true`, `--compile-mode`),
    at one size; beside them, in the full fine-tune, `cr_action_only` (CR with thoughts and the
    chunk-causal mask off: π0.5's network through CR's code), which tells CR's passes from what
    the thoughts add."""
    out = {}
    for recipe in args.recipes:
        fields, lora = RECIPES[recipe]
        out[recipe] = {}
        for label, compile_settings in (
            ("eager", {}),
            ("compiled", {"compile_model": True, "compile_mode": args.compile_mode}),
        ):
            settings = {**switches(args), **fields, **compile_settings}
            configs = {
                "pi05": ("pi05", cr_config(size, **settings)),
                "cr": ("cr", cr_config(size, **settings)),
            }
            if recipe == "full":
                configs["cr_action_only"] = (
                    "cr",
                    cr_config(size, slots=0, use_chunk_causal_mask=False, **settings),
                )
            rows = measure(configs, args, lora)
            ratios = {
                name: {k: rows[name][f"{k}_ratio"] for k in ("infer", "train")}
                for name in configs
                if name != "pi05"
            }
            out[recipe][label] = {"rows": rows} | {f"{name}/pi05": ratio for name, ratio in ratios.items()}
            pi05 = rows["pi05"]
            for name, ratio in ratios.items():
                print(
                    f"  {size} {recipe:<12}{label:<9}{name + ' / π0.5':<24}{ratio['infer']:>8.3f}{ratio['train']:>8.3f}"
                    f"   π0.5 s: {pi05['infer_s']:.4f}, {pi05['train_s']:.4f}",
                    flush=True,
                )  # fmt: skip
    return out


def print_table(size: str, table: dict) -> None:
    print(f"\n{size}: {'model':<14}{'infer_s':>10}{'train_s':>10}{'peak_mib':>10}")
    for model, row in table["rows"].items():
        print(
            f"{'':<{len(size) + 2}}{model:<14}{row['infer_s']:>10.4f}{row['train_s']:>10.4f}{row['peak_mib']:>10.0f}"
        )
    for name, ratio in table["ratios"].items():
        print(
            f"{'':<{len(size) + 2}}{name:<14}{ratio['infer_s']:>10.3f}{ratio['train_s']:>10.3f}{ratio['peak_mib']:>10.3f}"
        )
    print(f"{'':<{len(size) + 2}}memory goal (cr <= pi05 + {table['teacher_weights_mib']:.0f} MiB of teacher weights): "
          f"{'met' if table['memory_goal_met'] else 'NOT met'}")  # fmt: skip


def main():
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--sizes", nargs="+", default=["tiny", "bench"], choices=sorted(SIZES))
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=20, help="inference calls timed per model")
    parser.add_argument("--train-repeats", type=int, default=3)
    parser.add_argument("--no-scaling", action="store_true", help="skip the N_tau / H / camera grid")
    parser.add_argument("--passes", action="store_true", help="also time each Gemma pass per call")
    parser.add_argument(
        "--gradient-checkpointing", action="store_true", help="gradient_checkpointing=true on both models"
    )
    parser.add_argument("--compile", action="store_true", help="eager and compiled CR / π0.5 only")
    parser.add_argument("--compile-mode", default="default", help="torch.compile mode with --compile")
    parser.add_argument(
        "--recipes", nargs="+", default=list(RECIPES), choices=list(RECIPES), help="with --compile"
    )
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument(
        "--output",
        default=None,
        help="JSON (default results/benchmark.json, results/compile.json with --compile)",
    )
    parser.add_argument("--rss-probe", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.rss_probe:
        return rss_probe(json.loads(args.rss_probe))
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    device = "cuda" if "full" in args.sizes else "cpu"
    report = {
        "command": " ".join(["python -m", __spec__.name, *sys.argv[1:]]),
        "machine": {"platform": platform.platform(), "processor": platform.processor(), "threads": torch.get_num_threads(),
                    "device": torch.cuda.get_device_name() if device == "cuda" else "cpu", "torch": torch.__version__},
        "sizes": {},
    }  # fmt: skip
    args.output = args.output or str(RESULTS_DIR / ("compile.json" if args.compile else "benchmark.json"))
    for size in args.sizes:
        if args.compile:
            report["sizes"][size] = {"compile": compiled_table(size, args)}
            continue
        table = main_table(size, args)
        print_table(size, table)
        if size != "tiny" and not args.no_scaling:
            table["scaling"] = scaling(size, args)
        if args.passes:
            table["passes"] = pass_profile(size, args)
        report["sizes"][size] = table
    Path(args.output).write_text(json.dumps(report, indent=2))
    print(f"\nwrote {args.output}")


if __name__ == "__main__":
    main()
