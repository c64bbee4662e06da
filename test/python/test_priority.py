"""softtrack.priority: one thread's nice value, not its process's."""
import os
import threading

from softtrack.priority import lower_current_thread


def run_in_thread(nice):
    seen = {}

    def body():
        seen["took"] = lower_current_thread(nice)
        seen["nice"] = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())

    t = threading.Thread(target=body)
    t.start()
    t.join()
    return seen


def test_only_the_calling_thread_is_lowered():
    mine = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    seen = run_in_thread(min(19, mine + 7))
    assert seen == {"took": True, "nice": min(19, mine + 7)}
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == mine


def test_out_of_range_values_are_clamped():
    assert run_in_thread(40)["nice"] == 19
