from retnav.bench import run_benchmark


def test_dataset_benchmark_runs_small():
    (row,) = run_benchmark("dataset", small=True)
    assert row["benchmark"] == "dataset" and row["samples_per_s"] > 0


def test_collect_benchmark_runs_small():
    (row,) = run_benchmark("collect", small=True)
    assert row["frames"] > 0 and row["trajectories_per_min"] > 0
