"""LoadAwareThreads: the planner's thread count follows other processes' load."""

import os
import subprocess
import sys
import time

import pytest
import torch

from cedge_agent.runtime.threads import LoadAwareThreads, _busy_cpu_seconds


def test_choice_leaves_the_cores_others_use():
    t = LoadAwareThreads(cores=2)
    assert t.choose(2) == 2  # nothing measured yet
    t.others_busy = 1.0
    assert t.choose(2) == 1
    t.others_busy = 2.0
    assert t.choose(2) == 1  # never below one
    t.others_busy = 0.3
    assert t.choose(2) == 2
    assert t.choose(1) == 1  # the caller's count is the ceiling
    off = LoadAwareThreads(cores=2, enabled=False)
    off.others_busy = 1.0
    assert off.choose(2) == 2
    big = LoadAwareThreads(cores=16)
    big.others_busy = 3.0
    assert big.choose(8) == 8 and big.choose(16) == 13


def test_a_rise_in_load_is_taken_at_once_a_fall_at_half_weight():
    t = LoadAwareThreads(cores=2)
    t.record(0.67)  # one busy process beside a 2-thread burst on 2 cores
    assert t.others_busy == pytest.approx(0.67) and t.choose(2) == 1
    t.record(1.0)
    assert t.others_busy == pytest.approx(1.0)
    t.record(0.0)  # it left: one burst later the estimate is halved, still one thread
    assert t.others_busy == pytest.approx(0.5) and t.choose(2) == 1
    t.record(0.0)
    assert t.others_busy == pytest.approx(0.25) and t.choose(2) == 2
    t.record(-0.2)  # tick rounding can make the difference negative
    assert t.others_busy == pytest.approx(0.125)


def test_burst_sets_and_restores_the_callers_threads():
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        t = LoadAwareThreads(cores=2, min_burst_s=10.0, probe_first=False)  # too long to be measured: the estimate stays
        t.others_busy = 1.0
        with t.burst() as n:
            assert n == 1 and torch.get_num_threads() == 1
        assert torch.get_num_threads() == 2 and t.others_busy == 1.0
    finally:
        torch.set_num_threads(before)


def test_proc_stat_parsing(tmp_path):
    f = tmp_path / "stat"
    hz = os.sysconf("SC_CLK_TCK")
    # user nice system idle iowait irq softirq steal: busy = all but idle and iowait
    f.write_text(f"cpu  {hz} {hz} {hz} 500 7 {hz} 0 {hz} 0 0\ncpu0 1 2 3 4\n")
    assert _busy_cpu_seconds(str(f)) == pytest.approx(5.0)
    f.write_text("intr 1 2 3\n")
    assert _busy_cpu_seconds(str(f)) is None
    assert _busy_cpu_seconds(str(tmp_path / "missing")) is None


@pytest.mark.skipif(not os.path.exists("/proc/stat") or (os.cpu_count() or 1) < 2, reason="needs Linux, 2+ cores")
def test_a_busy_process_takes_a_thread_away():
    t = LoadAwareThreads(cores=2)
    busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        time.sleep(0.3)
        for _ in range(3):  # idle bursts (sleeping): all the busy CPU time is another process's
            with t.burst():
                time.sleep(0.3)
    finally:
        busy.kill()
        busy.wait()
    assert t.others_busy > 0.6
    assert t.choose(2) == 1


@pytest.mark.skipif(not os.path.exists("/proc/stat"), reason="needs Linux")
def test_this_process_own_work_is_not_counted_as_others():
    quiet = LoadAwareThreads(cores=2)
    for _ in range(2):  # sleeping bursts: what the rest of the machine does right now
        with quiet.burst():
            time.sleep(0.3)
    if quiet.others_busy > 0.3:
        pytest.skip(f"other processes keep {quiet.others_busy:.2f} cores busy: this test needs a quiet machine")
    t = LoadAwareThreads(cores=2)
    for _ in range(3):  # busy bursts of this process alone: its own CPU time is subtracted
        with t.burst():
            end = time.perf_counter() + 0.3
            while time.perf_counter() < end:
                pass
    assert t.others_busy < 0.5
    assert t.choose(2) == 2


@pytest.mark.skipif(_busy_cpu_seconds() is None, reason="needs Linux /proc/stat")
def test_the_first_burst_probes_the_load_before_choosing_its_threads():
    import subprocess
    import sys
    import time

    busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    before = torch.get_num_threads()
    try:
        time.sleep(0.3)
        torch.set_num_threads(2)
        t = LoadAwareThreads(cores=2, min_burst_s=10.0)
        with t.burst() as n:  # a busy process holds one of two cores: the first burst already knows it
            assert n == 1
        assert t.others_busy >= 0.6
        t2 = LoadAwareThreads(cores=2, min_burst_s=0.0, probe_first=False)
        with t2.burst(measure=False):
            time.sleep(0.3)
        assert t2.others_busy == 0.0  # a burst told not to measure leaves the estimate alone
    finally:
        busy.kill()
        busy.wait()
        torch.set_num_threads(before)
