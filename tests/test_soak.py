"""A CI-sized soak: a few hundred lockstep episodes of the four-process system (tiny models),
three in flight (as fast as the system goes: one at a time waits on every hop): every node's
memory flat over the second half (RSS sampled from /proc), nothing lost in the bag, no
rejected messages. The long soak with the shipped models is ``bench/soak.py``."""

from __future__ import annotations

from pathlib import Path

import pytest
from conftest import next_domain_id
from node_procs import make_tiny_models

from dfc_ros.nodes.launch import run_system
from dfc_ros.nodes.monitor import RssSampler, growth
from dfc_ros.nodes.process import SampleWindow


def test_sample_window_is_bounded():
    w = SampleWindow(capacity=4)
    for v in range(10):
        w.append(float(v))
    assert w.count == 10 and len(w) == 4 and sorted(w.values()) == [6.0, 7.0, 8.0, 9.0]


def test_growth_reads_the_episodes_not_start_up_or_shutdown():
    """A ramp while models load and a drop at shutdown are no growth; 2 MB per 1000 steps is."""
    t = [0.5 * i for i in range(60)]  # 30 s sampled; the episodes ran from 8 s to 26 s, 100 steps/s
    flat = [(x, min(300.0, 40 * x) if x <= 26.5 else 250.0) for x in t]
    leak = [(x, 300.0 + 0.2 * (x - 8) if x >= 8 else 40 * x) for x in t]
    assert abs(growth(flat, 1800, (8.0, 26.0))["mb_per_1000_steps"]) < 1e-9
    assert growth(leak, 1800, (8.0, 26.0))["mb_per_1000_steps"] == pytest.approx(2.0)
    assert growth(flat, 1800, (8.0, 26.0))["samples"] == 19


@pytest.mark.slow
def test_soak_memory_flat_and_counts_equal(tmp_path: Path):
    models = make_tiny_models(tmp_path / "models")
    domain = next_domain_id()
    # 5 samples a second: with every node on the EventsExecutor the 300 episodes take ~7 s on a
    # quiet machine, so the fit's half of the run holds ~18 samples (every 0.5 s: 7, under the 8).
    sampler = RssSampler(domain, period_s=0.2)
    sampler.start()
    try:
        s = run_system(episodes=300, mode="lockstep", static_bits=3, parallel_episodes=3,
                       bag=tmp_path / "soak.mcap", seed=1,
                       domain_id=domain, vqvae_path=models["vqvae"], robot_path=models["robot"],
                       workdir=tmp_path / "work", timeout_s=400, print_summary=False)
    finally:
        sampler.stop.set()
        sampler.join()
    assert s["episodes"] == 300 and s["rejected_messages"] == 0
    for topic, sent in s["topics"].items():
        assert s["recorded"][topic]["messages"] == sent["messages"], topic
    assert set(sampler.samples) == {"recorder", "robot", "observer", "sim"}
    for node, samples in sampler.samples.items():
        g = growth(samples, s["steps"], sampler.window(s))
        assert g["samples"] >= 8, (node, g)  # the fit saw the run, not its start-up or shutdown
        # Noise on a loaded 2-core machine reaches ~0.6 MB per 1000 steps over this short run;
        # keeping e.g. each message's tensors (> 1.5 KB a step) would exceed the bound.
        assert g["mb_per_1000_steps"] < 1.5, (node, g)
