"""CPU threads of predict/train (guide_bench.model.threads): the default from the usable CPUs
and the load, passive OpenMP waiting, one count for torch and numba, kept across a resume."""

from __future__ import annotations

import json
import os

import pytest

torch = pytest.importorskip("torch")

from guide_bench.core.protocol import load_protocol  # noqa: E402
from guide_bench.model import threads  # noqa: E402

P = load_protocol()


@pytest.mark.parametrize("load, cpus, online, processes, want", [
    (0.0, 2, 2, 1, 2),       # idle 2-core box: both cores
    (2.0, 2, 2, 1, 1),       # two busy processes on 2 cores: none free -> 1, never 0
    (1.4, 2, 2, 1, 1),       # 2 - 1.4 = 0.6 free -> 1
    (0.4, 2, 2, 1, 2),       # 1.6 free rounds to 2
    (12.0, 2, 2, 1, 1),      # the load 9-12
    (10.0, 4, 64, 1, 4),     # 64-CPU node, affinity 4: 54 free, capped at the 4 usable
    (62.0, 4, 64, 1, 2),     # 2 of the node's CPUs free
    (0.0, 4, 4, 2, 2),       # torchrun, 2 local processes share the 4 CPUs
    (0.0, 3, 3, 2, 1),       # 3 // 2
])
def test_default_threads_from_usable_cpus_and_load(load, cpus, online, processes, want, monkeypatch):
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    assert threads.default_threads(processes, load=load, cpus=cpus, online=online) == want


def test_a_users_omp_num_threads_caps_the_default(monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    assert threads.default_threads(load=0.0, cpus=4, online=4) == 1
    monkeypatch.setenv("OMP_NUM_THREADS", "junk")
    assert threads.default_threads(load=0.0, cpus=4, online=4) == 4


def test_cgroup_quota(tmp_path):
    p = tmp_path / "cpu.max"
    p.write_text("max 100000\n")
    assert threads.cgroup_quota(p) is None
    p.write_text("150000 100000\n")
    assert threads.cgroup_quota(p) == 2            # ceil(1.5)
    assert threads.cgroup_quota(tmp_path / "none") is None


def test_prepare_sets_passive_waiting_unless_the_user_chose(monkeypatch):
    monkeypatch.delenv("OMP_WAIT_POLICY", raising=False)
    threads.prepare()
    import os
    assert os.environ["OMP_WAIT_POLICY"] == "PASSIVE"
    monkeypatch.setenv("OMP_WAIT_POLICY", "ACTIVE")
    threads.prepare()
    assert os.environ["OMP_WAIT_POLICY"] == "ACTIVE"


@pytest.mark.parametrize("bad", [0, -1, 1.5, True, "2"])
def test_check_threads_refuses_nonsense(bad):
    with pytest.raises(ValueError, match="--threads must be an integer >= 1"):
        threads.check_threads(bad)


def test_use_threads_sets_torch_and_numba():
    import numba

    before_t, before_n = torch.get_num_threads(), numba.get_num_threads()
    try:
        assert threads.use_threads(1) == 1
        assert torch.get_num_threads() == 1 and numba.get_num_threads() == 1
    finally:
        numba.set_num_threads(before_n)
        torch.set_num_threads(before_t)


def test_train_resume_keeps_the_runs_thread_count(tmp_path, monkeypatch):
    from guide_bench.model import train as T
    from tests.train_helpers import FakeConfig, FakeGUIDE, make_cache

    cache = make_cache(tmp_path / "c", 1, 2)
    used = []
    real_use = T.use_threads
    monkeypatch.setattr(T, "use_threads", lambda n: used.append(n) or real_use(1))
    base = dict(cache=str(cache.path), out=str(tmp_path / "run"), config="fake", steps=2, warmup=1,
                ckpt_every=1, progress=False, seed=0)
    monkeypatch.setattr(T, "default_threads", lambda processes=1: 3)     # the machine's free CPUs now
    T.train(T.TrainOptions(**{**base, "steps": 1}), P, model_factory=FakeGUIDE, config=FakeConfig())
    monkeypatch.setattr(T, "default_threads", lambda processes=1: 1)     # later, under load
    T.train(T.TrainOptions(**base, extra={"resume": True}), P, model_factory=FakeGUIDE, config=FakeConfig())
    assert used == [3, 3]
    meta = json.loads((tmp_path / "run" / "checkpoints" / "step_000002" / "meta.json").read_text())
    assert meta["options"]["threads"] == 3
    T.train(T.TrainOptions(**base, threads=2, extra={"resume": True}), P, model_factory=FakeGUIDE,
            config=FakeConfig())                                         # an explicit count wins
    assert used[-1] == 2


def test_the_command_line_loads_no_openmp_runtime_before_the_command_runs():
    """``threads.prepare()`` in predict/train can only set the wait policy if torch (and with it
    libgomp, which reads the policy once) is not loaded yet when the command starts."""
    import subprocess
    import sys
    from pathlib import Path

    code = ("import re, sys\n"
            "from guide_bench import cli\n"
            "cli.build_parser()\n"
            "maps = open('/proc/self/maps').read()\n"
            "print('torch' in sys.modules, bool(re.search(r'libgomp|libiomp', maps)))\n")
    r = subprocess.run([sys.executable, "-c", code], cwd=Path(__file__).resolve().parents[1],
                       capture_output=True, text=True, check=True)
    assert r.stdout.split() == ["False", "False"]


def test_evaluate_run_sets_the_wait_policy_before_torch_is_imported(tmp_path):
    """evaluate-run's predicts run in its process: the policy must be set before its own first
    torch import (the wait policy seen at that import is recorded by an import hook)."""
    import subprocess
    import sys
    from pathlib import Path

    (tmp_path / "checkpoints").mkdir()
    code = ("import importlib.abc, os, sys\n"
            "seen = []\n"
            "class Hook(importlib.abc.MetaPathFinder):\n"
            "    def find_spec(self, name, path, target=None):\n"
            "        if name == 'torch' and not seen:\n"
            "            seen.append(os.environ.get('OMP_WAIT_POLICY'))\n"
            "sys.meta_path.insert(0, Hook())\n"
            "from guide_bench.model.evaluate_run import evaluate_run\n"
            f"evaluate_run(__import__('pathlib').Path({str(tmp_path)!r}), None, None, None)\n"
            "print(seen)\n")
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    r = subprocess.run([sys.executable, "-c", code], cwd=Path(__file__).resolve().parents[1],
                       capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "['PASSIVE']"
