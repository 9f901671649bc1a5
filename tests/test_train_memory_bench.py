"""bench/bench_train_memory.py without running it: cube shapes and the BENCHMARKS.md section."""

from bench import bench_train_memory as B
from egovel_jax.inference import CONFIGS


def test_cube_shapes_of_the_presets():
    assert B.cube_shape(CONFIGS["paper"].cube) == (256, 16, 192)
    assert B.cube_shape(CONFIGS["cpu"].cube) == (128, 16, 64)  # docs/training.md, the input


def test_markdown_section_replaces_or_appends(tmp_path):
    result = {"config": "cpu/4", "batch": 32, "microbatches": 4, "microbatch_frames": 8,
              "xla_temp_mib": 190.0, "xla_argument_mib": 34.0, "device_peak_mib": None,
              "peak_rss_mib": 1715.0, "rss_before_step_mib": 1454.0, "step_s": 1.43}  # fmt: skip
    section = B.markdown([result, {"config": "paper/8", "error": ["killed"]}], "2-core CPU", "cmd")
    assert section.startswith(B.HEADING) and "2-core CPU" in section
    assert "| `cpu/4` | 32 | 4 (8) | 190 MiB | 34 MiB | - | 1,715 MiB (1,454) | 1.43 s |" in section
    assert "| `paper/8` | failed: killed |" in section
    path = tmp_path / "BENCHMARKS.md"
    path.write_text("# Benchmarks\n\n## Network\n\ntext\n")
    B.update_markdown(path, section)
    B.update_markdown(path, section.replace("1.43 s", "1.50 s"))  # replaced, not appended
    text = path.read_text()
    assert text.count(B.HEADING) == 1 and "1.50 s" in text and "1.43 s" not in text
    assert text.startswith("# Benchmarks\n\n## Network\n\ntext\n")
    path.write_text(f"# B\n\n{B.HEADING}\n\nold\n\n## Notes\n\nkept\n")
    B.update_markdown(path, section)
    text = path.read_text()
    assert "old" not in text and text.endswith("## Notes\n\nkept\n")
