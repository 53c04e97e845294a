"""The oracle closed loop solves an easy episode of every Permanence task (tests/oracle_suite.py)."""
from oracle_suite import make_tests

oracle_run, test_every_task_of_the_suite_ran, test_oracle_solves_an_easy_episode = make_tests("Permanence")
