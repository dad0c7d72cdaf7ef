"""The per-operation benchmark: FLOPs from shapes, and a tiny end-to-end run. No timing asserts."""

import pytest

from mambaglue_loc.benchmark import latency, operations
from mambaglue_loc.models import native
from mambaglue_loc.synthetic import confs
from mambaglue_loc.synthetic.scene import default_scene_conf

TINY_SCENE = {k: v for k, v in confs["tiny"].items() if k in default_scene_conf}


def test_flops_from_shapes():
    assert operations.flops("aten::addmm", [[512], [1024, 768], [768, 512]]) == 2 * 1024 * 768 * 512
    q, k, v = [1, 4, 1024, 64], [1, 4, 900, 64], [1, 4, 900, 64]
    expected = 2 * 4 * 1024 * 900 * (64 + 64)
    assert operations.flops("aten::_scaled_dot_product_flash_attention_for_cpu", [q, k, v]) == (
        expected
    )
    assert operations.flops("mambaglue::attention 4x1024x900x64", []) == expected  # our kernel
    assert operations.flops("aten::bmm", [[2, 10, 8], [2, 8, 6]]) == 2 * 2 * 10 * 8 * 6
    assert operations.flops("aten::gelu", [[10, 10]]) == 0


def test_tiny_run_writes_the_table(tmp_path):
    output = tmp_path / "latency.md"
    operations.run("sift", 1, 1, output, "python -m test", 32, "exit", (320, 240), TINY_SCENE)
    text = output.read_text()
    section = latency.section_name("cpu", "sift")
    assert f"<!-- operations:{section}:32:exit:1:begin -->" in text and "| linears |" in text
    if native.mamba_branch() is not None:  # the kernel's time has its own row
        assert "| Mamba branch (native kernel) |" in text
    assert "| **total** |" in text and "GFLOP/s" in text
    peak = float(text.split("same threads: **")[1].split(" ")[0])
    assert peak > 0
    assert "Attention at one image's shape (32 tokens, fp32), GFLOP/s (of peak): fused " in text


def test_attention_parts_measure_the_fused_kernel_and_its_products():
    rates = operations.attention_parts(heads=2, size=64, head_dim=16, repeats=2)
    assert set(rates) == {"fused", "q k^T", "p v"} and all(r > 0 for r in rates.values())


@pytest.mark.parametrize("name", ["aten::mm", "aten::addmm"])
def test_flops_ignore_shapes_they_cannot_read(name):
    assert operations.flops(name, [[3]]) == 0
