"""The CPU thread-count policy of cagegs_ns.threads (affinity, quota and load mocked)."""

from __future__ import annotations

import pytest
import torch

from cagegs_ns import threads as T


@pytest.fixture
def restore_threads():
    old = torch.get_num_threads()
    yield
    torch.set_num_threads(old)


@pytest.fixture
def no_env(monkeypatch):
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)


@pytest.mark.parametrize(
    ("cpus", "busy", "machine", "expected"),
    [
        (2, 0.0, 2, 2),
        (2, 0.4, 2, 2),  # a little background work: both cores
        (2, 0.6, 2, 1),
        (2, 1.0, 2, 1),  # another single-threaded job
        (2, 3.5, 2, 1),  # overloaded: never below one
        (2, None, 2, 2),  # load unknown: every usable CPU
        (1, 0.0, 1, 1),
        (8, 2.0, 8, 6),
        (4, 8.0, 16, 2),  # half of a 16-CPU machine busy: half of our 4
        (4, 0.0, 64, 4),
    ],
)
def test_choose_threads(cpus, busy, machine, expected):
    assert T.choose_threads(cpus, busy, machine) == expected


def _mock_machine(monkeypatch, cpus: int, busy: float | None, machine_cpus: int | None = None):
    monkeypatch.setattr(T, "usable_cpus", lambda: cpus)
    monkeypatch.setattr(T, "machine_busy", lambda: busy)
    monkeypatch.setattr(T.os, "cpu_count", lambda: machine_cpus or cpus)


def test_auto_uses_one_thread_on_a_busy_machine(monkeypatch, no_env, restore_threads):
    _mock_machine(monkeypatch, cpus=2, busy=2.7)
    choice = T.thread_choice(None)
    assert (choice.threads, choice.cpus, choice.busy) == (1, 2, 2.7)
    assert "2.7" in choice.reason
    torch.set_num_threads(2)
    assert T.configure_threads(None) == 1
    assert torch.get_num_threads() == 1


def test_auto_uses_every_usable_cpu_when_quiet(monkeypatch, no_env, restore_threads):
    _mock_machine(monkeypatch, cpus=2, busy=0.1)
    torch.set_num_threads(1)
    assert T.configure_threads() == 2
    assert torch.get_num_threads() == 2


def test_explicit_count_wins_over_load(monkeypatch, no_env, restore_threads):
    _mock_machine(monkeypatch, cpus=2, busy=5.0)
    assert T.thread_choice(2).threads == 2
    assert T.configure_threads(2) == 2
    assert torch.get_num_threads() == 2
    _mock_machine(monkeypatch, cpus=2, busy=0.0)
    assert T.configure_threads(1) == 1
    assert torch.get_num_threads() == 1


def test_omp_num_threads_is_the_users_choice(monkeypatch, restore_threads):
    _mock_machine(monkeypatch, cpus=2, busy=0.0)
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    assert T.configure_threads(None) == 1
    monkeypatch.setenv("OMP_NUM_THREADS", "not a number")
    assert T.configure_threads(None) == 2


@pytest.mark.parametrize("bad", [0, -3])
def test_counts_below_one_raise(bad, restore_threads):
    before = torch.get_num_threads()
    with pytest.raises(ValueError, match="at least 1"):
        T.configure_threads(bad)
    assert torch.get_num_threads() == before


@pytest.mark.parametrize("bad", [1.5, "2", True])
def test_non_integer_counts_raise(bad, restore_threads):
    with pytest.raises(TypeError):
        T.configure_threads(bad)


def test_cgroup_quota(tmp_path):
    (tmp_path / "cpu.max").write_text("150000 100000\n")
    assert T.cgroup_cpu_quota(tmp_path) == pytest.approx(1.5)
    (tmp_path / "cpu.max").write_text("max 100000\n")
    assert T.cgroup_cpu_quota(tmp_path) is None
    v1 = tmp_path / "v1"
    (v1 / "cpu").mkdir(parents=True)
    (v1 / "cpu" / "cpu.cfs_quota_us").write_text("300000\n")
    (v1 / "cpu" / "cpu.cfs_period_us").write_text("100000\n")
    assert T.cgroup_cpu_quota(v1) == pytest.approx(3.0)
    (v1 / "cpu" / "cpu.cfs_quota_us").write_text("-1\n")
    assert T.cgroup_cpu_quota(v1) is None
    assert T.cgroup_cpu_quota(tmp_path / "missing") is None


def test_usable_cpus_follow_affinity_and_quota(monkeypatch):
    monkeypatch.setattr(T.os, "sched_getaffinity", lambda pid: {0, 1, 2, 3}, raising=False)
    monkeypatch.setattr(T, "cgroup_cpu_quota", lambda: None)
    assert T.usable_cpus() == 4
    monkeypatch.setattr(T, "cgroup_cpu_quota", lambda: 1.5)
    assert T.usable_cpus() == 1
    monkeypatch.setattr(T, "cgroup_cpu_quota", lambda: 0.2)
    assert T.usable_cpus() == 1
    monkeypatch.setattr(T.os, "sched_getaffinity", lambda pid: {3}, raising=False)
    monkeypatch.setattr(T, "cgroup_cpu_quota", lambda: 8.0)
    assert T.usable_cpus() == 1


def _fake_proc(root, running: int, own_states: list[str]):
    (root / "loadavg").write_text(f"1.00 0.50 0.20 {running}/321 4242\n")
    for i, state in enumerate(own_states):
        task = root / "self" / "task" / str(100 + i)
        task.mkdir(parents=True)
        task.joinpath("stat").write_text(f"{100 + i} (py thon) {state} 1 2 3\n")


def test_running_others_excludes_own_threads(monkeypatch, tmp_path):
    _fake_proc(tmp_path, running=5, own_states=["R", "S", "R", "S"])
    monkeypatch.setattr(T, "_PROC", tmp_path)
    assert T.running_others(samples=3, interval_s=0.0) == 3.0


def test_machine_busy_takes_the_larger_of_load_and_running(monkeypatch):
    monkeypatch.setattr(T.os, "getloadavg", lambda: (0.3, 0.2, 0.1))
    monkeypatch.setattr(T, "running_others", lambda: 2.0)
    assert T.machine_busy() == 2.0  # a job that just started is not in the load average yet
    monkeypatch.setattr(T, "running_others", lambda: None)
    assert T.machine_busy() == 0.3
    monkeypatch.setattr(T.os, "getloadavg", lambda: (3.0, 2.0, 1.0))
    monkeypatch.setattr(T, "running_others", lambda: 0.0)
    assert T.machine_busy() == 3.0


def test_adapt_revises_only_a_chosen_count(monkeypatch, no_env, restore_threads):
    _mock_machine(monkeypatch, cpus=2, busy=0.0)
    others = {"now": 0.0}
    monkeypatch.setattr(T, "running_others", lambda **kw: others["now"])
    assert T.configure_threads(None) == 2
    others["now"] = 2.0  # a job started beside ours
    assert T.adapt_threads() == 1
    assert torch.get_num_threads() == 1
    others["now"] = 0.0  # and ended
    assert T.adapt_threads() == 2
    T.configure_threads(2)  # given: never revised
    others["now"] = 4.0
    assert T.adapt_threads() == 2
    assert torch.get_num_threads() == 2


def test_current_choice_is_the_applied_one(monkeypatch, no_env, restore_threads):
    _mock_machine(monkeypatch, cpus=2, busy=1.5)
    T.configure_threads(None)
    assert T.current_choice().threads == 1 and "1.5" in T.current_choice().reason
    T.configure_threads(2)
    assert T.current_choice().threads == 2 and T.current_choice().busy is None


def test_background_overlaps_the_caller_and_returns_the_value():
    import threading

    started, release = threading.Event(), threading.Event()

    def work():
        started.set()
        assert release.wait(10)
        return b"png"

    job = T.Background(work)
    assert started.wait(10)  # running while the caller goes on
    release.set()
    assert job.result() == b"png" and job.result() == b"png"
    assert job.seconds > 0


def test_background_error_is_raised_by_result():
    def fails():
        raise RuntimeError("drawing failed")

    job = T.Background(fails)
    with pytest.raises(RuntimeError, match="drawing failed"):
        job.result()
