"""The oracle closed loop solves an easy episode of every Counting task (tests/oracle_suite.py)."""
from oracle_suite import make_tests

oracle_run, test_every_task_of_the_suite_ran, test_oracle_solves_an_easy_episode = make_tests("Counting")


def test_the_suite_files_cover_every_task():
    import os

    import envs
    from oracle_suite import SUITES, suite_tasks
    here = os.path.dirname(os.path.abspath(__file__))
    assert sorted(t for s in SUITES for t in suite_tasks(s)) == sorted(envs.TASKS) and len(envs.TASKS) == 16
    assert all(os.path.exists(os.path.join(here, f"test_oracle_{s.lower()}.py")) for s in SUITES)
