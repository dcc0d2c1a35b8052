"""What a CR policy puts on the Hugging Face Hub: the inference artefact and a CR model card.

`write_hub_folder` stages exactly what is uploaded (config.json, the student: model.safetensors
or a PEFT run's adapter files, train_config.json, README.md; never the teacher); `push_folder`
uploads it and, when the Hub is unreachable, fails with a message that says where the local
checkpoint is.
"""

from dataclasses import fields
from pathlib import Path

from huggingface_hub import HfApi, ModelCard, ModelCardData

from .adapters import adapter_config
from .checkpoints import save_inference_files
from .configuration_cr import CRConfig

CITATION = """@techreport{wu2026continuous,
  title       = {Continuous Reasoning for Vision-Language-Action},
  author      = {Wu, Yueh-Hua and Matsushima, Tatsuya and Ota, Kei},
  institution = {AIRoA},
  year        = {2026},
  month       = {May}
}"""

CARD_FIELDS = (
    "paligemma_variant", "action_expert_variant", "dtype", "chunk_size", "action_chunk_len", "n_action_steps",
    "num_thought_slots", "latent_dim", "wae_rec_weight", "wae_mmd_weight", "verify_weight", "ema_decay",
    "wae_trains_thoughts", "wae_near_identity_init",
    "thought_curriculum_steps", "expert_reads_prefix", "use_gaussian_latent", "use_chunk_causal_mask",
    "use_thoughts", "use_self_verification", "image_resolution", "tokenizer_name",
)  # fmt: skip


def training_command(train_config) -> str:
    """The lerobot-train call that reproduces the run from its uploaded train_config.json."""
    command = "lerobot-train --config_path=train_config.json"
    if train_config is None:
        return command
    run = train_config
    return f"{command}  # policy.type=cr, dataset.repo_id={run.dataset.repo_id}, steps={run.steps}, batch_size={run.batch_size}"


def model_card(config: CRConfig, train_config=None, dataset_meta=None, adapter=None) -> ModelCard:
    """The README.md of a CR policy repo: use, training run, configuration table, citation.
    `adapter`: the PEFT config of a PEFT run, whose base the card names."""
    dataset = train_config.dataset.repo_id if train_config is not None else None
    data = ModelCardData(
        license=config.license or "apache-2.0",
        library_name="lerobot",
        pipeline_tag="robotics",
        tags=sorted(set(config.tags or []) | {"robotics", "lerobot", "cr", "continuous-reasoning"}),
        datasets=dataset,
        base_model="lerobot/pi05_base" if config.pretrained_path else None,
    )
    values = {f.name: getattr(config, f.name) for f in fields(config)}
    table = "\n".join(f"| `{name}` | `{values[name]}` |" for name in CARD_FIELDS)
    run = ""
    if dataset_meta is not None:
        run = (
            f"\nDataset `{dataset_meta.repo_id}`: {dataset_meta.total_episodes} episodes, "
            f"{dataset_meta.total_frames} frames at {dataset_meta.fps} fps.\n"
        )
    repo = config.repo_id or "<this repo>"
    holds = "the inference artefact (the student; the EMA teacher stays in the training checkpoint)"
    if adapter is not None:
        holds = (
            f"a {adapter.peft_type.value} adapter (r={getattr(adapter, 'r', None)}) on the base policy "
            f"`{adapter.base_model_name_or_path}`, which loading fetches, and the policy's buffers "
            "(the EMA teacher stays in the training checkpoint)"
        )
    body = f"""
# Continuous Reasoning (CR) policy

A *Continuous Reasoning for Vision-Language-Action* policy (Wu, Matsushima, Ota, AIRoA 2026; π0.5 backbone with continuous-thought slots, a WAE Gaussian latent, a chunk-causal flow-matching
action expert and EMA self-verification), trained with LeRobot and the `lerobot_policy_cr` plugin.
The repo holds {holds}.

## Use

```bash
pip install lerobot_policy_cr
lerobot-eval --policy.path={repo} --env.type=<env>
python -m lerobot_policy_cr.policy_server --policy_path={repo} --device=cuda   # binds loopback: reach it by SSH tunnel
```

## Training

```bash
{training_command(train_config)}
```
{run}
## Configuration

| field | value |
|---|---|
{table}

## Citation

```bibtex
{CITATION}
```
"""
    return ModelCard(f"---\n{data.to_yaml()}\n---\n{body}")


def write_hub_folder(policy, folder: Path, train_config=None, state_dict=None, dataset_meta=None) -> Path:
    """Stage the upload in `folder`: the student's inference files, train_config.json, README.md."""
    folder.mkdir(parents=True, exist_ok=True)
    save_inference_files(policy, folder, state_dict=state_dict)
    model_card(policy.config, train_config, dataset_meta, adapter_config(policy.model)).save(
        folder / "README.md"
    )
    if train_config is not None:
        train_config.save_pretrained(folder)
    return folder


def push_folder(folder: Path, repo_id: str, private: bool | None, local_checkpoint: str) -> str:
    """Upload a staged folder; an unreachable Hub is a clear error that leaves local files as they are."""
    try:
        api = HfApi()
        repo_id = api.create_repo(repo_id=repo_id, private=private, exist_ok=True).repo_id
        api.upload_folder(
            repo_id=repo_id,
            repo_type="model",
            folder_path=folder,
            commit_message="Upload CR policy and model card",
        )
    except Exception as error:
        raise ConnectionError(
            f"Could not push the CR policy to the Hub repo {repo_id!r} ({type(error).__name__}: {error}). "
            f"Nothing was changed locally: the checkpoint is in {local_checkpoint}. Push it later with "
            f"`huggingface-cli upload {repo_id} <checkpoint>/pretrained_model` (leave out teacher.safetensors)."
        ) from error
    return repo_id
