"""A trainer run that takes seconds, for the tests' shared run and the benchmarks' quick modes."""

QUICK_TRAINER_FLAGS = ["--eps", "1.2", "--budget", "24", "--epochs", "10", "--neigh-budget", "4",
                       "--k-max", "2", "--n-jobs", "1", "--validation", "256",
                       "--final-search", "256", "--certificate", "1000",
                       "--judging", "8"]  # fmt: skip
"""Flags of a real trainer run that takes seconds (20 expert traces, two iterations): the
benchmarks' quick modes and the tests' shared run. README's smoke test is the same run with
the default ``--n-jobs``."""
