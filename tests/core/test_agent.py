"""The agent: batched over the vehicle axis it is exactly n separate distributed agents."""

import numpy as np

from sitl.world import World
from swarmctl.core import agent
from swarmctl.core.messages import AgentMessage
from swarmctl.runtime.bus import Bus
from swarmctl.runtime.params import agent_params
from swarmctl.runtime.sim import seeds
from tests.conftest import mission


def _swarm(name, **overrides):
    lm = mission(name, **overrides)
    rng_world, rng_comms, agent_seed = seeds(lm.mission.seed)
    world = World(lm.mission, lm.profile, rng_world)
    p = agent_params(lm.mission, lm.profile)
    bus = Bus(
        p.nbr,
        p.nbr_used,
        lm.mission.vehicles.count,
        drop=lm.mission.comms.drop,
        latency_steps=lm.mission.comms.latency_steps,
        rng=rng_comms,
    )
    return lm, world, p, bus, agent_seed


def test_batched_swarm_equals_separate_agents():
    for name in ("track", "lab_occlusion"):
        lm, world_a, p, bus_a, seed = _swarm(name, duration=30)
        _, world_b, _, bus_b, _ = _swarm(name, duration=30)
        n = lm.mission.vehicles.count
        state = agent.init(p, seed)
        singles = [p.select(np.array([i])) for i in range(n)]
        states = [agent.init(q, seed) for q in singles]
        for _ in range(lm.mission.steps):
            meas = world_a.sense()
            state, msg = agent.prepare(p, state, meas)
            state, cmd = agent.update(p, state, meas, bus_a.exchange(msg))
            world_a.step(getattr(cmd, "velocity" if world_a.kind == "velocity" else "accel"))

            meas_b = world_b.sense()
            msgs = []
            for i, q in enumerate(singles):
                states[i], m_i = agent.prepare(q, states[i], meas_b.take(np.array([i])))
                msgs.append(m_i.data)
            inbox = bus_b.exchange(AgentMessage(np.concatenate(msgs), n))
            cmds = []
            for i, q in enumerate(singles):
                rows = np.array([i])
                states[i], c_i = agent.update(q, states[i], meas_b.take(rows), inbox.take(rows))
                cmds.append(c_i.velocity if world_b.kind == "velocity" else c_i.accel)
            world_b.step(np.concatenate(cmds))
            assert np.array_equal(world_a.position, world_b.position)
        assert np.array_equal(state.x, np.concatenate([s.x for s in states]))


def test_agent_reads_only_its_own_inbox_row():
    lm, world, p, bus, seed = _swarm("track", duration=5)
    state = agent.init(p, seed)
    meas = world.sense()
    state, msg = agent.prepare(p, state, meas)
    inbox = bus.exchange(msg)
    _, cmd = agent.update(p, state, meas, inbox)
    # corrupt every row but vehicle 1's: its command must not change
    data = inbox.data.copy()
    data[np.arange(lm.mission.vehicles.count) != 1] = 1e6
    _, cmd2 = agent.update(p, state, meas, AgentMessage(data, inbox.n_total))
    assert np.array_equal(cmd.accel[1], cmd2.accel[1])
    assert not np.array_equal(cmd.accel[0], cmd2.accel[0])


def test_message_carries_what_the_paper_lists():
    lm, world, p, bus, seed = _swarm("track", duration=5)
    state = agent.init(p, seed)
    meas = world.sense()
    state, msg = agent.prepare(p, state, meas)
    assert np.array_equal(msg.sender, np.arange(4)) and np.all(msg.stamp == 0) and np.all(msg.seq == 0)
    assert np.array_equal(msg.delta, meas.delta)
    assert np.array_equal(msg.q, meas.target) and np.all(msg.q_valid)
    assert np.array_equal(msg.x_bar, state.x_bar)
    assert np.array_equal(msg.theta, state.theta)
    assert np.array_equal(msg.phase_stamp[np.arange(4), np.arange(4)], np.zeros(4))


def test_pattern_respreads_when_a_vehicle_leaves_and_returns():
    """Vehicle 4 goes silent: its relayed phase ages out and the other three spread 2 pi / 3 apart; when
    it talks again the four spread 2 pi / 4 apart (the default gains follow the number of phases seen)."""
    from swarmctl.core.messages import STAMP
    from swarmctl.core.pattern import spread_error

    lm, world, p, bus, seed = _swarm("track", duration=200)
    state = agent.init(p, seed)
    gone = p.nbr == 3

    def run(steps, silent):
        nonlocal state
        for _ in range(steps):
            meas = world.sense()
            state, msg = agent.prepare(p, state, meas)
            inbox = bus.exchange(msg)
            if silent:
                data = inbox.data.copy()
                data[gone, STAMP] = -1.0                     # nobody hears vehicle 4
                data[gone, 17:] = np.nan                     # nor anything it relayed
                inbox = AgentMessage(data, inbox.n_total)
            state, cmd = agent.update(p, state, meas, inbox)
            world.step(cmd.accel)

    run(600, silent=False)
    assert spread_error(state.theta) < 1e-3
    run(600, silent=True)
    assert spread_error(state.theta[:3]) < 1e-3               # three vehicles, 120 degrees apart
    run(600, silent=False)
    assert spread_error(state.theta) < 1e-3
