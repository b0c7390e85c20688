"""The daemon's pure core: replay cursor, scene tick (batched solve), broadcaster slots, metrics."""

from __future__ import annotations

import asyncio
import sys
from pathlib import Path

import numpy as np
import pytest

from avatar_server.daemon.broadcast import AvatarFrame, Client, Tick
from avatar_server.daemon.config import AvatarConfig, SourceConfig
from avatar_server.daemon.metrics import ClientStats, Metrics
from avatar_server.daemon.scene import Scene
from avatar_server.daemon.sources import ReplayCursor, arrays_from_frames, load_source
from avatar_server.errors import UsageError
from avatar_server.offline import bundled_recordings_dir
from avatar_server.sensors import Role, SensorFrames
from avatar_server.solvers import make_solver
from avatar_server.wire import StreamEncoder

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_architecture import violations  # noqa: E402

WALK = bundled_recordings_dir() / "cmu_131_01_walk_kneel.avrec"
SIT = bundled_recordings_dir() / "cmu_75_17_sit.avrec"


@pytest.fixture(scope="module")
def walk():
    return load_source(SourceConfig("recording", WALK))


@pytest.mark.parametrize("module", ["config", "sources", "scene", "metrics", "codec"])
def test_the_daemon_core_modules_are_pure(module):
    bad = violations(f"avatar_server.daemon.{module}")
    assert not bad, "a pure daemon module reaches I/O:\n" + "\n".join(sorted(bad.values()))


# --- replay cursor ------------------------------------------------------------------------------


def test_cursor_emits_samples_in_real_time_stamped_with_their_due_host_time(walk):
    cur = ReplayCursor(walk, start_host_s=100.0)
    rel = walk.arrays.t_s - walk.arrays.t_s[0]
    got, _ = cur.take_due(100.0 + 0.5)
    assert len(got) == int(np.count_nonzero(rel <= 0.5))
    assert [s.t_s for s in got] == pytest.approx((100.0 + rel[: len(got)]).tolist())
    assert {s.role for s in got[:4]} == set(Role)
    more, _ = cur.take_due(100.5)
    assert more == []  # nothing is emitted twice


def test_cursor_rate_seek_and_loop(walk):
    period = walk.period_s
    cur = ReplayCursor(walk, 0.0, rate=2.0, seek_s=1.0)
    got, _ = cur.take_due(0.25)  # 0.5 s of data from 1.0 s on, at double speed
    rel = walk.arrays.t_s - walk.arrays.t_s[0]
    assert len(got) == int(np.count_nonzero((rel >= 1.0) & (rel <= 1.5)))
    assert got[0].t_s == pytest.approx((rel[rel >= 1.0][0] - 1.0) / 2)
    # looping: after one period the first samples come again, later in host time
    cur = ReplayCursor(walk, 0.0)
    first, _ = cur.take_due(period + 0.001)
    assert len(first) == len(rel) + int(np.count_nonzero(rel <= 0.001))
    assert first[len(rel)].t_s == pytest.approx(period)
    assert all(np.diff([s.t_s for s in first]) >= 0)
    # not looping: it ends
    cur = ReplayCursor(walk, 0.0, loop=False)
    cur.take_due(period * 3)
    assert cur.finished and cur.next_due_s() is None


def test_bvh_style_frames_become_time_ordered_samples():
    n = 5
    q = np.zeros((n, 4, 4))
    q[..., 0] = 1
    frames = SensorFrames(np.arange(n) / 30, np.random.default_rng(0).normal(size=(n, 4, 3)), q, np.ones((n, 4), bool))
    a = arrays_from_frames(frames)
    assert len(a) == 4 * n and np.all(np.diff(a.t_s) >= 0)
    assert a.role.tolist()[:4] == [0, 1, 2, 3]
    np.testing.assert_array_equal(a.position_m[4 * 2 + 3], frames.position_m[2, 3])


# --- scene -----------------------------------------------------------------------------------------


def _scene_with(walk, names, solver="paper", **src):
    scene = Scene()
    for n in names:
        scene.add(AvatarConfig(n, SourceConfig("recording", WALK, **src), solver), walk)
    return scene


def test_avatars_with_one_source_and_body_share_a_batch_and_solve_as_if_alone(walk):
    scene = _scene_with(walk, ["a", "b"])
    sit = load_source(SourceConfig("recording", SIT))
    scene.add(AvatarConfig("c", SourceConfig("recording", SIT), "paper"), sit)
    assert sorted(len(g.members) for g in scene.groups.values()) == [1, 2]
    assert scene.snapshot() == []  # nobody is ready yet
    cur_a, cur_b = ReplayCursor(walk, 0.0), ReplayCursor(walk, 0.0, seek_s=3.0)
    alone = make_solver("paper", scene.by_name("b").skeleton, scene.by_name("b").mounts, walk.floor_y_m)
    for t in np.arange(0.0, 0.5, 1 / 60):
        scene.ingest(scene.by_name("a").id, cur_a.take_due(t)[0])
        samples_b = cur_b.take_due(t)[0]
        scene.ingest(scene.by_name("b").id, samples_b)
        inputs = scene.snapshot()
        if not inputs:
            continue
        assert [len(gi.members) for gi in inputs] == [2]  # "c" has no samples: not solved
        solved = {s.avatar.name: s for s in Scene.solve(inputs)}
        assert set(solved) == {"a", "b"}
        lat = scene.by_name("b").latest
        ref = alone.solve(SensorFrames(np.array([lat.newest_t_s]), lat.position_m[None], lat.orientation_wxyz[None],
                                       lat.valid[None], lat.grip[None]))
        np.testing.assert_allclose(solved["b"].pose.local_rot, ref.local_rot, atol=1e-9)
        np.testing.assert_allclose(solved["b"].pose.root_pos_m, ref.root_pos_m, atol=1e-9)
        assert solved["b"].t_sample_s == pytest.approx(max(s.t_s for s in samples_b) if samples_b else lat.newest_t_s)
    assert scene.snapshot() == []  # no fresh input, no tick


def test_virtual_actors_of_different_bodies_share_one_natural_batch_and_solve_as_if_alone(walk):
    """Natural avatars replaying recordings of different bodies (and floors) are one batch
    (a skeleton batch); each avatar's pose is what its own solver gives it."""
    from avatar_server.solvers.batch import SkeletonBatch

    scene = _scene_with(walk, ["a"], solver="natural")
    sit = load_source(SourceConfig("recording", SIT))
    scene.add(AvatarConfig("c", SourceConfig("recording", SIT), "natural"), sit)
    assert [len(g.members) for g in scene.groups.values()] == [2]
    g = scene.group_of(scene.by_name("a"))
    assert isinstance(g.solver.skeleton, SkeletonBatch)
    alone = {n: make_solver("natural", scene.by_name(n).skeleton, scene.by_name(n).mounts, scene.by_name(n).floor_y_m)
             for n in "ac"}
    cursors = {"a": ReplayCursor(walk, 0.0), "c": ReplayCursor(sit, 0.0)}
    solved_ticks = 0
    for t in np.arange(0.0, 0.6, 1 / 60):
        for n, cur in cursors.items():
            scene.ingest(scene.by_name(n).id, cur.take_due(t)[0])
        inputs = scene.snapshot()
        if not inputs:
            continue
        solved = {s.avatar.name: s for s in Scene.solve(inputs)}
        solved_ticks += 1
        for n in "ac":
            lat = scene.by_name(n).latest
            ref = alone[n].solve(SensorFrames(np.array([lat.newest_t_s]), lat.position_m[None],
                                              lat.orientation_wxyz[None], lat.valid[None], lat.grip[None]))
            np.testing.assert_allclose(solved[n].pose.local_rot, ref.local_rot, atol=1e-9)
            np.testing.assert_allclose(solved[n].pose.root_pos_m, ref.root_pos_m, atol=1e-9)
    assert solved_ticks > 20
    scene.remove(scene.by_name("c").id)  # one body left: a plain skeleton again
    assert not isinstance(scene.group_of(scene.by_name("a")).solver.skeleton, SkeletonBatch)


def test_ids_are_stable_by_name_and_membership_changes_regroup(walk):
    scene = _scene_with(walk, ["a", "b"])
    ida = scene.by_name("a").id
    scene.remove(scene.by_name("a").id)
    assert [len(g.members) for g in scene.groups.values()] == [1]
    scene.add(AvatarConfig("a", SourceConfig("recording", WALK), "paper"), walk)
    assert scene.by_name("a").id == ida
    with pytest.raises(UsageError):
        scene.add(AvatarConfig("a", SourceConfig("recording", WALK), "paper"), walk)


def test_context_goes_to_the_right_avatar_of_a_batch_and_survives_regrouping(walk):
    scene = _scene_with(walk, ["a", "b"], solver="natural")
    b = scene.by_name("b")
    assert scene.set_context(b.id, weapon_drawn=True) == {"casualty_nearby": False, "weapon_drawn": True}
    assert scene.set_context(b.id, casualty_nearby=None) == {"casualty_nearby": False, "weapon_drawn": True}
    g = scene.group_of(b)
    assert g.solver._context.tolist() == [-1, 1]  # FIRING for b only
    scene.remove(scene.by_name("a").id)
    assert scene.group_of(b).solver._context.tolist() == [1]
    paper = _scene_with(walk, ["p"], solver="paper")
    with pytest.raises(UsageError, match="takes no context"):
        paper.set_context(paper.by_name("p").id, weapon_drawn=True)


def test_calibrate_needs_data_then_gives_the_avatar_its_own_skeleton(walk):
    scene = _scene_with(walk, ["a", "b"])
    a = scene.by_name("a")
    with pytest.raises(UsageError, match="no valid sample"):
        scene.calibrate(a.id)
    scene.ingest(a.id, ReplayCursor(walk, 0.0).take_due(0.05)[0])
    before = a.skeleton
    scene.calibrate(a.id)
    assert a.skeleton is not before and len(scene.groups) == 2


# --- broadcaster slots ---------------------------------------------------------------------------


def _ticks(n_ticks: int, avatars=(0, 1)):
    from avatar_server.skeleton import build_skeleton
    from avatar_server.solvers.pose import Pose
    from avatar_server.wire import AvatarFrame as WireFrame

    skel = build_skeleton()
    encs = {a: StreamEncoder(skel, a) for a in avatars}
    rng = np.random.default_rng(1)
    out = []
    for t in range(n_ticks):
        frames = []
        for a in avatars:
            rot = np.broadcast_to(np.eye(3), (1, skel.n_joints, 3, 3)).copy()
            ang = 0.05 * t + rng.normal() * 0.01
            rot[0, 1] = [[np.cos(ang), 0, np.sin(ang)], [0, 1, 0], [-np.sin(ang), 0, np.cos(ang)]]
            pose = Pose(np.array([[0.0, 1.0, 0.01 * t]]), rot, np.zeros(1, int), np.zeros(1, int),
                        np.ones((1, 2), bool))
            frames.append(AvatarFrame(encs[a].encode(WireFrame.from_pose(pose, 0, t, t)), float(t)))
        out.append(Tick(t + 1, float(t), tuple(frames)))
    return out


def _client() -> Client:
    async def send(_):
        pass

    async def make():
        return Client(1, send, ClientStats())

    return asyncio.run(make())


def test_slot_keeps_only_the_newest_frame_per_avatar_and_counts_drops():
    ticks = _ticks(5)
    c = _client()
    for t in ticks:
        c.offer(t)
    assert len(c.slot) == 2 and c.stats.drops == 8  # 4 replaced frames of each of 2 avatars
    seq, t_send, sections, newest = c.take()
    assert seq == 5 and t_send == 4.0 and newest == 4.0 and len(sections) == 2
    # first frames a client gets are keyframes
    assert sections == [f.section.key for f in ticks[-1].frames]
    assert c.take() is None


def test_client_gets_deltas_when_it_kept_up_and_older_base_deltas_after_a_drop():
    ticks = _ticks(4)
    c = _client()
    c.offer(ticks[0])
    c.take()
    c.offer(ticks[1])
    _, _, sections, _ = c.take()
    assert sections == [f.section.delta for f in ticks[1].frames]  # kept up: plain deltas
    c.offer(ticks[2])
    c.offer(ticks[3])  # ticks[2] dropped
    _, _, sections, _ = c.take()
    assert sections == [f.section.bytes_for(2) for f in ticks[3].frames]
    assert all(s != f.section.key for s, f in zip(sections, ticks[3].frames, strict=True))


def test_subscription_filters_avatars_and_forces_keyframes():
    ticks = _ticks(3)
    c = _client()
    c.offer(ticks[0])
    c.take()
    c.subscribe(frozenset({1}))
    c.offer(ticks[1])
    _, _, sections, _ = c.take()
    assert sections == [ticks[1].frames[1].section.key]


def test_clients_that_kept_up_share_one_message_per_tick_and_others_get_their_own():
    from avatar_server.wire.codec import assemble_frame_message as assemble

    ticks = _ticks(4, avatars=(0, 1, 2))
    a, b, late, one = _client(), _client(), _client(), _client()
    one.subscribe(frozenset({2}))
    for c in (a, b, late, one):
        c.offer(ticks[0])
        c.take_message(assemble)
    for t in ticks[1:3]:
        for c in (a, b, one):
            c.offer(t)
            assert c.take_message(assemble) is not None
        late.offer(t)  # behind: it takes nothing until ticks[3]
    ma, mb = a.take_message(assemble), b.take_message(assemble)
    assert ma is None and mb is None  # taken already
    for c in (a, b, late, one):
        c.offer(ticks[3])
    ma, mb, ml, mo = (c.take_message(assemble) for c in (a, b, late, one))
    assert ma[0] is mb[0]  # assembled once, shared
    frames = ticks[3].frames
    assert ma == (assemble(4, 3.0, [f.section.delta for f in frames]), 3.0)
    assert ml == (assemble(4, 3.0, [f.section.bytes_for(1) for f in frames]), 3.0)  # base: ticks[0]
    assert mo == (assemble(4, 3.0, [frames[2].section.delta]), 3.0)
    assert late.stats.drops == 6 and a.stats.drops == 0  # ticks[1] and [2] replaced, 3 avatars each
    # the cache never hands a client a delta against a base it does not hold
    fresh = _client()
    fresh.offer(ticks[3])
    assert fresh.take_message(assemble)[0] == assemble(4, 3.0, [f.section.key for f in frames])


def test_metrics_render_prometheus_text():
    m = Metrics()
    m.clients[3] = ClientStats(frames_sent=5, drops=2)
    m.latency_s.observe(0.003)
    m.latency_s.observe(2.0)
    text = m.render()
    assert "avatar_server_clients 1" in text
    assert 'avatar_server_client_drops_total{client="3"} 2' in text
    assert 'avatar_server_latency_seconds_bucket{le="0.004"} 1' in text
    assert 'avatar_server_latency_seconds_bucket{le="+Inf"} 2' in text
    assert "# TYPE avatar_server_solve_seconds histogram" in text


def test_latest_input_holds_the_last_finite_sample_and_marks_bad_ones_invalid():
    from avatar_server.daemon.scene import LatestInput
    from avatar_server.sensors import SensorSample

    li = LatestInput()
    good = SensorSample(Role.HEAD, np.array([0.0, 1.7, 0.0]), np.array([1.0, 0.0, 0.0, 0.0]), 1.0)
    li.update(good)
    assert li.valid[Role.HEAD] and li.seen[Role.HEAD] and li.fresh
    for k, bad in enumerate(([np.nan, 1.7, 0.0], [0.0, np.inf, 0.0])):
        li.update(SensorSample(Role.HEAD, np.array(bad), np.array([1.0, 0.0, 0.0, 0.0]), 2.0 + k))
        assert not li.valid[Role.HEAD] and li.t_s[Role.HEAD] == 2.0 + k
        np.testing.assert_array_equal(li.position_m[Role.HEAD], [0.0, 1.7, 0.0])  # held, not overwritten
    li.update(SensorSample(Role.HEAD, np.array([0.0, 1.6, 0.0]), np.array([np.nan, 0.0, 0.0, 0.0]), 4.0))
    assert not li.valid[Role.HEAD]
    li.update(SensorSample(Role.HEAD, np.array([0.0, 1.6, 0.1]), np.array([1.0, 0.0, 0.0, 0.0]), 3.5))
    assert not li.valid[Role.HEAD] and li.t_s[Role.HEAD] == 4.0  # an older sample is ignored
    li.update(SensorSample(Role.HEAD, np.array([0.0, 1.6, 0.1]), np.array([1.0, 0.0, 0.0, 0.0]), 5.0, valid=False))
    assert not li.valid[Role.HEAD]
    li.update(SensorSample(Role.HEAD, np.array([0.0, 1.5, 0.1]), np.array([1.0, 0.0, 0.0, 0.0]), 6.0))
    assert li.valid[Role.HEAD]
    np.testing.assert_array_equal(li.position_m[Role.HEAD], [0.0, 1.5, 0.1])
