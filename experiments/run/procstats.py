"""CPU and memory of a run's processes, from ``/proc`` (Linux; elsewhere the figures are empty).

:class:`CpuWindow` is what the launcher keeps in a run's timing record (``timing.cpu`` of
``summary.json``): the CPU each role used per step over a steady window of the run, the
processes' memory, and the launcher's CPU by thread. The readings it is made of
(:func:`cpu_s`, :func:`thread_cpu_s`, :func:`thread_split`, :func:`memory_mib`) are plain
functions of a PID or of this process.
"""

from __future__ import annotations

import os
import threading
import time

import numpy as np


def cpu_s(pid: int) -> float | None:
    """CPU seconds (user + system, all threads) a live process has used; None where unknown
    (no ``/proc``, or the process is gone)."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            fields = f.read().rsplit(b")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


def thread_cpu_s() -> dict[str, tuple[str, float]]:
    """CPU seconds used so far by each of this process's threads (``/proc/self/task/*/schedstat``),
    by thread id, with its group: Zenoh's pools by name without the number (``tx``, ``rx``,
    ``acc``, ``net``, ...), ``loop`` (the calling thread: the run loop) and ``python`` (the other
    Python threads: the recorder's callback thread, the fork server's reader); empty where
    ``/proc`` is missing. :func:`thread_split` turns two of these into a window's figures."""
    loop = str(threading.get_native_id())
    found: dict[str, tuple[str, float]] = {}
    try:
        tids = os.listdir("/proc/self/task")
        with open("/proc/self/comm", "rb") as f:
            own = f.read().decode(errors="replace").strip()  # what threads not named otherwise are called
    except OSError:
        return found
    for tid in tids:
        try:
            with open(f"/proc/self/task/{tid}/comm", "rb") as f:
                comm = f.read().decode(errors="replace").strip()
            with open(f"/proc/self/task/{tid}/schedstat", "rb") as f:
                ns = int(f.read().split()[0])
        except (OSError, ValueError, IndexError):
            continue  # a thread that ended meanwhile
        pool, _, number = comm.rpartition("-")
        if tid == loop:
            name = "loop"
        elif comm == own:
            name = "python"
        else:
            name = pool if pool and number.isdigit() else comm
        found[tid] = (name, ns / 1e9)
    return found


def thread_split(before: dict[str, tuple[str, float]], after: dict[str, tuple[str, float]]) -> dict[str, float]:
    """CPU seconds each thread group used between two :func:`thread_cpu_s` readings, never
    negative. A thread present at both counts its difference; one that appeared in between
    (absent before, or its id reused by a thread of another group) counts all it used, all of
    it inside the window; one that ended in between is left out (what it used after ``before``
    is unknown): a group's figure is then a lower bound."""
    split: dict[str, float] = {}
    for tid, (name, s1) in after.items():
        name0, s0 = before.get(tid, (None, 0.0))
        used = s1 - s0 if name0 == name else s1
        split[name] = split.get(name, 0.0) + max(0.0, used)
    return split


def memory_mib(pid: int) -> dict[str, float]:
    """``VmRSS`` (resident memory) and ``RssAnon`` (its private, anonymous part) of a live
    process in MiB, from ``/proc/<pid>/status``, and ``Pss`` (``/proc/<pid>/smaps_rollup``:
    each shared page divided by the number of processes mapping it, so the processes' Pss
    add up to the machine's memory they use); what is unknown is left out."""
    found = {}
    try:
        with open(f"/proc/{pid}/status", "rb") as f:
            for line in f:
                name, _, value = line.partition(b":")
                if name in (b"VmRSS", b"RssAnon"):
                    found[name.decode()] = int(value.split()[0]) / 1024  # kB
    except (OSError, ValueError, IndexError):
        pass
    try:  # the proportional share: shared pages divided among the processes that map them
        with open(f"/proc/{pid}/smaps_rollup", "rb") as f:
            for line in f:
                name, _, value = line.partition(b":")
                if name == b"Pss":
                    found["Pss"] = int(value.split()[0]) / 1024
                    break
    except (OSError, ValueError, IndexError):
        pass
    return found


class CpuWindow:
    """CPU used per step by each role, over a steady window of the run (10 % to 90 % of its
    steps: process start-up and shutdown left out), from ``/proc``: the cost that sets how
    many steps per second a machine's cores can carry. At the window's end it also reads
    each process's resident memory (``VmRSS``), in MiB: ``agent_rss_mib`` (median over the
    agent processes), ``agent_rss_max_mib``, ``world_rss_mib``, ``launcher_rss_mib`` (router
    and recorder), and ``agent_anon_mib``, the median agent's private anonymous part
    (``RssAnon``: what one more agent costs; the rest of its RSS is mostly shared libraries,
    held once for all processes) and ``agent_pss_mib``, the median agent's proportional set
    size (shared pages split among their users: with the fork server the imported modules'
    pages are shared by every agent). ``launcher_threads_ms_per_step`` splits the launcher's
    CPU by thread (:func:`thread_cpu_s`)."""

    def __init__(self, steps: int, pids: dict[str, int], vehicles: tuple[str, ...] = ()):
        self.lo, self.hi = max(1, steps // 10), max(2, (9 * steps) // 10)
        self.pids = dict(pids, launcher=os.getpid())
        # --vehicles mavlink: the stand-ins' processes, summed as ``vehicles_ms_per_step`` (the
        # world's place; there is none)
        self.vehicles = frozenset(vehicles)
        self.first: tuple[int, float, dict] | None = None
        self.threads0: dict[str, tuple[str, float]] = {}
        self.figures: dict | None = None

    def _sample(self) -> dict[str, float | None]:
        return {name: cpu_s(pid) for name, pid in self.pids.items()}

    def at(self, step: int) -> None:
        """Called as steps complete: the window opens at its first step and, at its last,
        ``figures`` is set (empty where ``/proc`` could not tell)."""
        if self.first is None and step >= self.lo:
            self.first = (step, time.monotonic(), self._sample())
            self.threads0 = thread_cpu_s()
        elif self.first is not None and self.figures is None and step >= self.hi:
            self.figures = self._window_figures(step)

    def _window_figures(self, step: int) -> dict:
        """The CPU figures of the window that ends at ``step``, then the memory ones."""
        s0, t0, c0 = self.first
        c1, n, wall = self._sample(), step - s0, time.monotonic() - t0
        threads = thread_cpu_s()
        used = {k: c1[k] - c0[k] for k in c0 if c0[k] is not None and c1[k] is not None}
        if self.vehicles:
            used["vehicles"] = sum(used.pop(k) for k in list(used) if k in self.vehicles)
        support = "vehicles" if self.vehicles else "world"
        agents = [v for k, v in used.items() if k not in (support, "launcher")]
        if n <= 0 or wall <= 0 or support not in used or "launcher" not in used or not agents:
            return {}
        figures = {
            "window_steps": n,
            "agent_ms_per_step": round(1e3 * sum(agents) / len(agents) / n, 3),
            f"{support}_ms_per_step": round(1e3 * used[support] / n, 3),
            "launcher_ms_per_step": round(1e3 * used["launcher"] / n, 3),  # router + recorder
            "total_ms_per_step": round(1e3 * sum(used.values()) / n, 3),
            "cores_busy": round(sum(used.values()) / wall, 3),
            "cores": os.cpu_count(),
        }
        # which of the launcher's threads use it (Zenoh's routing, the recorder, the run loop)
        split = {k: round(1e3 * v / n, 3) for k, v in thread_split(self.threads0, threads).items()}
        if split:
            figures["launcher_threads_ms_per_step"] = dict(sorted(split.items(), key=lambda kv: -kv[1]))
        figures.update(self._memory_figures())
        return figures

    def _memory_figures(self) -> dict:
        """Each role's memory now (the class docstring), in MiB."""
        figures: dict = {}
        mem = {k: memory_mib(pid) for k, pid in self.pids.items()}
        not_agents = {"world", "launcher"} | self.vehicles
        agent_rss = [m["VmRSS"] for k, m in mem.items() if k not in not_agents and "VmRSS" in m]
        agent_anon = [m["RssAnon"] for k, m in mem.items() if k not in not_agents and "RssAnon" in m]
        if agent_rss:
            figures.update({"agent_rss_mib": round(float(np.median(agent_rss)), 1),
                            "agent_rss_max_mib": round(max(agent_rss), 1)})
        if agent_anon:
            figures["agent_anon_mib"] = round(float(np.median(agent_anon)), 1)
        agent_pss = [m["Pss"] for k, m in mem.items() if k not in not_agents and "Pss" in m]
        if agent_pss:
            figures["agent_pss_mib"] = round(float(np.median(agent_pss)), 1)
        figures.update({f"{k}_rss_mib": round(mem[k]["VmRSS"], 1) for k in ("world", "launcher")
                        if "VmRSS" in mem.get(k, {})})
        vehicle_rss = [mem[k]["VmRSS"] for k in self.vehicles if "VmRSS" in mem.get(k, {})]
        if vehicle_rss:
            figures["vehicle_rss_mib"] = round(float(np.median(vehicle_rss)), 1)
        return figures
