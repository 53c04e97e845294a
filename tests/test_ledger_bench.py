"""The ledger benchmark runs end to end at a tiny size and agrees with its NumPy loop."""
import json

from ledger_jax.bench import ledger as bench


def test_bench_ledger_tiny(capsys):
    rc = bench.main(["--episodes", "16", "--frames", "40", "--objects", "2", "--ref-episodes", "2",
                     "--repeats", "1", "--json"])
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rc == 0 and res["agrees_with_numpy_loop"] is True
    assert res["track_frames"] == 16 * 40 * 2 and res["numpy_loop_scaled_from"]["episodes"] == 2


def test_bench_bad_args():
    import pytest
    with pytest.raises(SystemExit):
        bench.main(["--episodes", "0"])
