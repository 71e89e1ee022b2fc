"""The benchmark script runs and writes its figures (no timing is asserted: the numbers are reported)."""

from __future__ import annotations

import json

import torch
from suite import fitted_exponent, human_parser, main, random_tree_crf


def test_fitted_exponent_recovers_a_power_law():
    sizes = [1.0, 2.0, 4.0, 8.0]
    assert abs(fitted_exponent(sizes, [3 * s**1.5 for s in sizes]) - 1.5) < 1e-9


def test_human_parser_at_another_orientation_count_keeps_the_trained_weights():
    parser = human_parser(24)
    assert parser.edge_model.num_orientations == 24
    part = parser.edge_model.crf.parts[1]
    assert part.alpha_theta.shape == (24,) and bool(torch.isfinite(part.alpha_theta).all())
    twelve = human_parser(12).edge_model.crf.parts[1]
    # resampled on the even orientations, the angular histogram is the trained one
    torch.testing.assert_close(part.alpha_theta[::2], twelve.alpha_theta)
    filters = parser.edge_model.crf.filter_bank.filters
    torch.testing.assert_close(filters[1], human_parser(12).edge_model.crf.filter_bank.filters[1])


def test_random_trees_have_the_asked_number_of_parts():
    assert random_tree_crf(7, 4, torch.device("cpu")).num_parts == 7


def test_the_benchmark_writes_its_table_as_json(tmp_path, capsys):
    out = tmp_path / "bench.json"
    args = ["--orientations", "6", "--repeat", "1", "--batches", "1", "--no-epoch", "--no-scaling", "--no-memory"]
    args += ["--command-images", "2", "--command-repeat", "1"]
    assert main([*args, "--parse-root", str(tmp_path / "absent"), "--json", str(out)]) == 0
    figures = json.loads(out.read_text())
    assert figures["header"]["orientations"] == 6 and "synthetic" in figures["header"]["images"]
    timed = {row["what"]: row for row in figures["rows"] if "median_s" in row}
    assert "sum-product (upward + downward)" in timed and "forward + backward, edge model" in timed
    # the parse command's per-photo row is a difference of two noisy runs: not asserted
    assert all(row["median_s"] > 0 for row in timed.values() if "per photo" not in row["what"])
    assert figures["matmul_gflops"] > 0
    assert "python -m torchparse parse, 2 photos" in timed and figures["command_startup_s"] > 0
    assert "full iterative parse from RGB" in capsys.readouterr().out
    # every exact unary method, on every case, gives the FFT's responses
    methods = [row for row in figures["rows"] if row["section"] == "unary"]
    assert {row["what"].split(": ")[1] for row in methods} >= {"FFT", "direct (library)", "grouped conv2d"}
    assert len({row["what"].split(": ")[0] for row in methods}) == 7
    assert all(row["max_abs_diff"] < 1e-3 for row in methods)


def test_keep_freed_memory_applies_on_glibc_and_changes_no_result():
    import platform

    from torchparse.allocator import keep_freed_memory

    crf = random_tree_crf(4, 4, torch.device("cpu"))
    feats = torch.rand(1, 1, 40, 36)
    with torch.no_grad():
        before = crf(feats).log_partition
        applied = keep_freed_memory()
        after = crf(feats).log_partition
    if platform.system() == "Linux" and platform.libc_ver()[0] == "glibc":
        assert applied
    assert torch.equal(before, after)


def test_the_interleaved_comparison_runs_two_checkouts_side_by_side(tmp_path, capsys):
    """bench/ab.py with this checkout as both versions (synthetic images: no PARSE folder)."""
    import importlib.util
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    spec = importlib.util.spec_from_file_location("bench_ab", root / "bench" / "ab.py")
    ab = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ab)
    try:
        absent = str(tmp_path / "absent")
        assert ab.main([str(root), "--what", "map,sum-product", "--rounds", "1", "--parse-root", absent]) == 0
    finally:
        for name in [n for n in sys.modules if n.startswith("torchparse_base")]:
            del sys.modules[name]
    out = capsys.readouterr().out
    assert "map" in out and "sum-product" in out and "new/base" in out
