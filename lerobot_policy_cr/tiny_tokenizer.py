"""The small tokenizer shipped with the package, so the tiny size trains offline with no flag.

A byte-level BPE (any text encodes, unseen words included) of `TINY_VOCAB_SIZE` tokens whose
vocabulary holds each of the numbers 0-255 that π0.5 writes for the discretised state as
one token, with PaliGemma's special-token ids (<pad>=0, <eos>=1, <bos>=2, <unk>=3) and a
leading <bos>. `build_tiny_tokenizer` made the packaged copy; tests build their own with it.

The config names the packaged copy by `PACKAGED_TOKENIZER`, a name rather than a path, so a
saved checkpoint resolves it on any machine that has this package.
"""

import itertools
import random
from importlib.resources import files
from pathlib import Path

from .backbone import TINY_VOCAB_SIZE

PACKAGED_TOKENIZER = "lerobot_policy_cr:tiny_tokenizer"
SPECIAL_TOKENS = ["<pad>", "<eos>", "<bos>", "<unk>"]

# Task strings of the paper's robots and of the simulated benchmarks CR is evaluated on.
_TASK_TEXT = """
pick up the yellow bowl from the desk, stack the yellow bowl on the grey bowl, pick up the
light-blue bowl from the desk, and stack the light-blue bowl on the yellow bowl.
pick up the green socks from the desk, place the green socks into the basket, pick up the
handkerchief from the desk, place the handkerchief into the basket, pick up the yellow socks
from the desk, and place the yellow socks into the basket.
pick up the light-blue spoon from the grey bowl, place the spoon in the yellow bowl, pick up the
pink fork from the grey bowl, and place the fork in the yellow bowl.
pick up the yellow dish from the desk, place the yellow dish in the wooden dish rack, pick up the
green dish from the desk, and place the green dish in the wooden dish rack.
pick up the mug that is not at a rectangle corner, and place it at the missing rectangle corner.
pick up the coffee bottle on the right, and place it into the box labeled 1.
pick up the box labeled 2, and place it beside the box labeled 1.
pick up the right-hand bottle from the shelves, place it next to any mug on the table, pick up
the left-hand bottle from the shelves, and place it next to a mug that does not already have a bottle.
reach the goal position. press the button. open the drawer. close the drawer. open the door.
close the door. push the puck to the goal. open the window. close the window. press the button
from the top. press the button next to the wall. push the T-shaped block onto the target.
insert the peg into the socket. transfer the cube to the other arm. turn on the stove. turn off
the stove. put the bowl on the plate. put the cream cheese in the bowl. move the object to the
left, right, front, back, up, down. grasp lift carry rotate slide turn move place put push pull.
red blue green yellow orange purple white black brown grey small large tall short near far.
"""


def _training_corpus(seed: int = 0) -> list[str]:
    rng = random.Random(seed)
    tasks = [t.strip() for t in _TASK_TEXT.replace("\n", " ").split(".") if t.strip()]
    numbers = [" ".join(str(rng.randrange(256)) for _ in range(8)) for _ in range(2000)]
    every_number = [" ".join(map(str, range(256)))] * 40
    prompts = [
        f"Task: {task}, State: {state};\nAction: "
        for task, state in zip(itertools.cycle(tasks), numbers, strict=False)
    ]
    return every_number + prompts + tasks * 20


def build_tiny_tokenizer(output_dir: str | Path) -> Path:
    """Train the tiny byte-level BPE and save it with `save_pretrained` into `output_dir`."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, processors, trainers
    from transformers import PreTrainedTokenizerFast

    tokenizer = Tokenizer(models.BPE())
    tokenizer.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tokenizer.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=TINY_VOCAB_SIZE,
        special_tokens=SPECIAL_TOKENS,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    tokenizer.train_from_iterator(_training_corpus(), trainer=trainer)
    tokenizer.post_processor = processors.TemplateProcessing(
        single="<bos> $A", pair="<bos> $A $B", special_tokens=[("<bos>", tokenizer.token_to_id("<bos>"))]
    )
    fast = PreTrainedTokenizerFast(
        tokenizer_object=tokenizer, pad_token="<pad>", eos_token="<eos>", bos_token="<bos>", unk_token="<unk>"
    )
    output_dir = Path(output_dir)
    fast.save_pretrained(output_dir)
    return output_dir


def resolve_tokenizer_name(name: str) -> str:
    """The packaged tokenizer's directory for `PACKAGED_TOKENIZER`, else `name` unchanged."""
    if name == PACKAGED_TOKENIZER:
        return str(files("lerobot_policy_cr") / "assets" / "tiny_tokenizer")
    return name


def load_tokenizer(name: str):
    """AutoTokenizer for a Hub id, a local directory, or `PACKAGED_TOKENIZER`, with an offline hint."""
    from transformers import AutoTokenizer

    try:
        return AutoTokenizer.from_pretrained(resolve_tokenizer_name(name), trust_remote_code=False)
    except OSError as error:
        raise OSError(
            f"Could not load the tokenizer {name!r} (no such local directory, and the Hub is unreachable "
            "or the repo is gated). Pass a local tokenizer directory with --policy.tokenizer_name=<dir> "
            f"(e.g. one saved by `AutoTokenizer.from_pretrained({name!r}).save_pretrained(<dir>)` on a "
            f"machine with Hub access), or {PACKAGED_TOKENIZER!r} for the packaged tiny tokenizer."
        ) from error
