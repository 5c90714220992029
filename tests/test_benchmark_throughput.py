"""``benchmarks/throughput.py`` rebuilt without ``--measure`` keeps the earlier fresh timing instead of dropping it."""

from benchmark_scripts import load

throughput = load("throughput")

REPORT = """# Throughput

Command: `python benchmarks/throughput.py --measure --algos ppo`. Machine: x86_64.

## Training env steps/s and wall time per algorithm

| old | table |

## Fresh timing

| algo | env steps/s |
|---|---|
| ppo | 25.0 |
"""


def test_earlier_fresh_timing_is_kept_with_its_command(tmp_path):
    path = tmp_path / "throughput.md"
    assert throughput.earlier_fresh_timing(str(path)) == []  # no earlier report
    path.write_text(REPORT)
    kept = throughput.earlier_fresh_timing(str(path))
    assert "`python benchmarks/throughput.py --measure --algos ppo`" in kept[0]
    assert kept[2:] == ["| algo | env steps/s |", "|---|---|", "| ppo | 25.0 |"]
    # a report that kept it already keeps it unchanged, naming the measuring command, not the rebuilding one
    path.write_text("Command: `python benchmarks/throughput.py`.\n\n## Fresh timing\n\n" + "\n".join(kept) + "\n")
    assert throughput.earlier_fresh_timing(str(path)) == kept


def test_a_report_without_fresh_timing_keeps_nothing(tmp_path):
    path = tmp_path / "throughput.md"
    path.write_text(REPORT.split("## Fresh timing")[0])
    assert throughput.earlier_fresh_timing(str(path)) == []
