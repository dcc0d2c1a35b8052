"""benchmarks/gpu_check.py at the tiny size on the CPU, so that the GPU check cannot rot before a
GPU is lent. (Its compiled latencies are left out here: compiling costs minutes on 2 cores, and
test_compile.py covers compile_model=true.)"""

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parents[1]


def test_gpu_check_runs_at_the_tiny_size_on_cpu(tmp_path):
    output = tmp_path / "gpu_check.json"
    command = [
        sys.executable,
        "-m",
        "benchmarks.gpu_check",
        "--size=tiny",
        "--device=cpu",
        "--compile-mode=none",
        "--repeats=2",
    ]
    result = subprocess.run(
        [*command, f"--output={output}"], check=False, capture_output=True, text=True, timeout=600, cwd=ROOT
    )
    assert result.returncode == 0, result.stderr[-3000:]
    report = json.loads(output.read_text())
    assert report["device"] == "cpu" and report["size"] == "tiny"
    cells = {
        f"{recipe} / {model}"
        for recipe in ("full fine-tune", "expert only", "LoRA r=16")
        for model in ("pi05", "cr")
    }
    assert set(report["training"]) == cells
    for row in report["training"].values():
        # on a CPU the peak is memory_cr's exact count of real tensors; its estimate counts meta ones
        assert row["peak_bytes"] == row["estimate_bytes"] > 0
    assert report["teacher"]["moves"] and report["teacher"]["dtypes"] == ["torch.float32"]
    eager = report["inference"]["eager"]
    assert eager["pi05"] > 0 and eager["cr"] > 0
    # every timed call computed one chunk: none was popped from CR's action queue, none sampled twice
    assert eager["chunks_per_call"] == {"pi05": 1.0, "cr": 1.0}
    assert list(report["inference"]) == ["eager"]
