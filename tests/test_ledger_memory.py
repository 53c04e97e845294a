"""The MEMORY JSON reproduces the paper appendix's ledger from arrays."""
import json
import re

import numpy as np
import pytest

from ledger_jax.ledger import stationary_intervals
from ledger_jax.ledger.memory import memory_dict, memory_text
from datafiles import data_file


DEMO = ("The robot arm lifts the red cube (A) and places it on top of the green cube (B), then lifts both cubes "
        "together and sets them down next to the blue cube (C). Finally, the robot arm presses down on the stacked "
        "cubes (A and B) while they remain in place beside C.\n\nPress timing, answered separately: There is no "
        "pressing action observed in the video. All movements involve lifting and placing the cubes, but none of "
        "the objects are pressed down by the robot arm. Therefore, no object is pressed, and there is no sequence "
        "of placements immediately before or after a press.")


def appendix_arrays():
    """The appendix episode as 0-based arrays (ticks - 1)."""
    R = 4
    rests = {0: [(1, 99, (142.5, 76.5)), (112, 141, (117.6, 86.3)), (162, 170, (142.5, 73.4))],
             1: [(1, 88, (119.0, 93.4)), (111, 142, (144.8, 79.9)), (162, 170, (119.1, 93.3))],
             2: [(1, 170, (120.4, 128.0))]}
    s = -np.ones((3, R), int)
    e = -np.ones((3, R), int)
    m = np.zeros((3, R, 2))
    for i, rs in rests.items():
        for k, (a, b, mu) in enumerate(rs):
            s[i, k], e[i, k], m[i, k] = a - 1, b - 1, mu
    return dict(ids="ABC", descriptions=["red cube (small red cube)", "green cube (small green cube)",
                                         "blue cube (small blue cube)"],
                position=[[142.5, 73.3], [119.1, 93.4], [120.4, 127.8]], visible=[True] * 3,
                covered_since=[34] * 3, rest_start=s, rest_end=e, rest_mean=m, near_px=12.8, demonstration=DEMO)


def paper_memory_lines():
    tex = open(data_file("ledger-paper-appendix.tex")).read()
    block = tex[tex.index("MEMORY:\n") + len("MEMORY:\n"):tex.index("\nCOMPLETED THIS EPISODE:")]
    return block.strip().split("\n")


def test_reproduces_appendix_layout_and_values():
    text = memory_text(memory_dict(**appendix_arrays()))
    paper = paper_memory_lines()
    ours = text.split("\n")
    k = next(i for i, l in enumerate(paper) if l.startswith(' "demonstration"'))
    assert ours[:k] == paper[:k]                       # every line up to the (line-wrapped) transcript
    joined = " ".join(l.strip() for l in paper[k:])    # the paper wraps the string over lines
    joined = re.sub(r"\s+", " ", joined)
    assert json.loads("\n".join(paper[:k]) + "\n" + joined) == json.loads(text)


def test_roundtrip_events_and_empty():
    a = appendix_arrays()
    ev = [[{"t": [9, 99], "kind": "highlighted"}], [], []]
    d = memory_dict(**{**a, "demonstration": None}, events=ev)
    assert d["objects"][0]["events"] == [{"t": [10, 100], "kind": "highlighted"}]
    assert "events" not in d["objects"][1]
    assert json.loads(memory_text(d)) == d and d["demonstration"] is None
    empty = memory_dict(ids=[], descriptions=[], position=np.zeros((0, 2)), visible=np.zeros(0, bool),
                        covered_since=np.zeros(0, int), rest_start=np.zeros((0, 2), int),
                        rest_end=np.zeros((0, 2), int), rest_mean=np.zeros((0, 2, 2)), near_px=10)
    assert json.loads(memory_text(empty)) == empty
    one = memory_dict(**{**a, "rest_start": -np.ones((3, 2), int), "rest_end": -np.ones((3, 2), int),
                         "rest_mean": np.zeros((3, 2, 2)), "covered_since": [-1, 3, -1]})
    assert json.loads(memory_text(one)) == one
    assert one["objects"][0]["rests"] == [] and one["objects"][1]["covered_since"] == 4
    assert one["objects"][0]["covered_since"] is None


def test_from_intervals_ticks_are_one_based():
    p = np.zeros((10, 2), np.float32) + [12.34, 56.78]
    p[5:] += 30
    iv = stationary_intervals(p[None], np.ones((1, 10), bool), still_px=1.0, min_len=2, max_intervals=3)
    d = memory_dict(ids="A", descriptions=["red cube (small red cube)"], position=p[-1:], visible=[True],
                    covered_since=[-1], rest_start=iv.start, rest_end=iv.end, rest_mean=iv.mean, near_px=12.8)
    assert d["objects"][0]["rests"] == [{"t": [1, 5], "position": [12.3, 56.8]},
                                        {"t": [6, 10], "position": [42.3, 86.8]}]


def test_bad_shapes_name_the_field():
    a = appendix_arrays()
    with pytest.raises(ValueError, match="position"):
        memory_dict(**{**a, "position": np.zeros((2, 2))})
    with pytest.raises(ValueError, match="rest_mean"):
        memory_dict(**{**a, "rest_mean": np.zeros((3, 4))})
