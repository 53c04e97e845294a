"""CUDA MPS for ``--workers`` (``ledger_jax.mps``), with fake ``nvidia-cuda-mps-control``
executables (no GPU here): which modes start a daemon, the environment handed to the children,
the stop, and the errors that name field 'mps'. The scheduler's use of it is tested in
tests/test_workers.py; MPS itself ran on an H100 through ledger_jax/bench/gpu_explore.sh."""
import os
import sys

import pytest

from ledger_jax import config as C
from ledger_jax import mps as M


def _fake(tmp_path, rc=0):
    log = tmp_path / "calls.txt"
    exe = tmp_path / "fake-mps-control"
    exe.write_text(f"#!{sys.executable}\nimport os, sys\n"
                   f"open({str(log)!r}, 'a').write(' '.join(sys.argv[1:]) + '|' + ('' if '-d' in sys.argv else "
                   f"sys.stdin.read().strip()) + '|' + os.environ.get('CUDA_MPS_PIPE_DIRECTORY', '') + '\\n')\n"
                   f"print('fake failure', file=sys.stderr) if {rc} else None\nsys.exit({rc})\n")
    exe.chmod(0o755)
    return str(exe), log


def test_a_daemon_starts_with_private_directories_and_quits(tmp_path, monkeypatch):
    monkeypatch.delenv("CUDA_MPS_PIPE_DIRECTORY", raising=False)
    exe, log = _fake(tmp_path)
    m = M.Mps("auto", 4, "mjx", control=exe)
    env = m.start()
    assert set(env) == {"CUDA_MPS_PIPE_DIRECTORY", "CUDA_MPS_LOG_DIRECTORY"}
    assert all(os.path.isdir(d) for d in env.values()) and m.state == "on (private daemon)"
    assert log.read_text() == f"-d||{env['CUDA_MPS_PIPE_DIRECTORY']}\n"
    m.stop()
    m.stop()                                        # once only
    assert log.read_text().splitlines()[1:] == [f"|quit|{env['CUDA_MPS_PIPE_DIRECTORY']}"]
    assert not os.path.exists(env["CUDA_MPS_PIPE_DIRECTORY"])


def test_modes_that_start_nothing(tmp_path, monkeypatch):
    monkeypatch.delenv("CUDA_MPS_PIPE_DIRECTORY", raising=False)
    exe, log = _fake(tmp_path)
    for mode, workers, backend, state in (("off", 8, "mjx", "off"), ("auto", 1, "mjx", "off (one worker)"),
                                          ("auto", 8, "cpu", "off (backend cpu)")):
        m = M.Mps(mode, workers, backend, control=exe)
        assert m.start() == {} and m.state == state
        m.stop()
    monkeypatch.setenv("CUDA_MPS_PIPE_DIRECTORY", "/run/someone-elses-mps")
    m = M.Mps("on", 8, "mjx", control=exe)
    assert m.start() == {} and m.state == "external (/run/someone-elses-mps)"
    assert not log.exists()


def test_auto_falls_back_to_time_slicing_and_on_is_an_error(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("CUDA_MPS_PIPE_DIRECTORY", raising=False)
    m = M.Mps("auto", 4, "mjx", control="")            # not on PATH
    assert m.start() == {} and "not found" in m.state
    assert "time slicing" in capsys.readouterr().err
    with pytest.raises(C.ConfigError, match="field 'mps': 'on' but CUDA MPS cannot start: .*not found"):
        M.Mps("on", 4, "mjx", control="").start()
    exe, _ = _fake(tmp_path, rc=1)
    m = M.Mps("auto", 4, "mjx", control=exe)
    assert m.start() == {} and "exited 1: fake failure" in m.state
    with pytest.raises(C.ConfigError, match="field 'mps'.*exited 1: fake failure"):
        M.Mps("on", 4, "mjx", control=exe).start()
    with pytest.raises(C.ConfigError, match="field 'mps': 'on' needs a GPU backend"):
        M.Mps("on", 4, "cpu", control=exe).start()


def test_bad_mps_value_names_the_field():
    with pytest.raises(C.ConfigError, match="field 'mps': unknown value 'yes'.*valid: auto, on, off"):
        C.validate(C.from_mapping({"mps": "yes"}))
    assert C.SweepConfig().mps == "auto" and C.from_mapping({"mps": "off"}).mps == "off"
