"""Tests of the 2-D simulator: API shape, determinism, physics truth, sensors and the scripted experts."""
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import pytest

import sim

SMALL = dict(rgb_size=(160, 120), depth_size=(160, 120), tactile_size=(100, 75))
NONE = sim.SensorConfig(enabled=())


def run_expert(task, seed, sensors=NONE, **params):
    env = sim.make(task, sensors=sensors, **params)
    obs, info, log = env.reset(seed), None, []
    expert = env.expert(seed)
    while (signs := expert.act(obs, info)) is not None:
        obs, _, term, trunc, info = env.step(env.move_for(signs))
        log.append((obs, info))
        if term or trunc:
            break
    return env, info, log


def test_make_rejects_unknown_task():
    with pytest.raises(ValueError, match="juggling"):
        sim.make("juggling")
    assert set(sim.TASKS) == {"pouring", "peg_insertion"}
    assert set(sim.default_steps("pouring")) == {"hold", "+x", "-x", "+phi", "-phi"}
    assert len(sim.default_steps("peg_insertion")) == 7


@pytest.mark.parametrize("task", sim.TASKS)
def test_determinism(task):
    a, b = (sim.make(task, sensors=sim.SensorConfig(**SMALL)) for _ in range(2))
    oa, ob = a.reset(3), b.reset(3)
    moves = [a.move_for(s) for s in np.eye(4)[[0, 3, 3]]] + [np.zeros(4)]
    for m in moves:
        oa, *_ = a.step(-m)
        ob, *_ = b.step(-m)
    for k in oa["samples"]:
        for (ta, va), (tb, vb) in zip(oa["samples"][k], ob["samples"][k]):
            assert ta == tb and np.array_equal(va, vb), k


@pytest.mark.parametrize("task", sim.TASKS)
def test_sensor_shapes_dtypes_rates(task):
    senses = ("rgb", "depth", "tactile", "audio", "pose")
    env = sim.make(task, sensors=sim.SensorConfig(enabled=senses, **SMALL))
    obs = env.reset(0)
    assert obs["t"] == 0.0 and all(len(obs["samples"][k]) == 1 for k in senses)
    counts = {k: 0 for k in senses}
    audio_t, n_audio = [], 0
    for _ in range(10):                                   # 2 s
        obs, *_ = env.step(np.zeros(4))
        for k, samples in obs["samples"].items():
            info = env.streams[k]
            for t, v in samples:
                assert v.dtype == info.dtype
                if k != "audio":
                    assert v.shape == info.shape
                    assert t <= obs["t"] + 1e-9
            counts[k] += len(samples)
        (t, chunk), = obs["samples"]["audio"]
        audio_t.append(t)
        n_audio += len(chunk)
    assert counts["rgb"] == 60 and counts["depth"] == 60 and counts["tactile"] == 30 and counts["pose"] == 10
    assert n_audio == 2 * 44100                          # contiguous: no gaps, no overlaps
    assert np.allclose(np.diff(audio_t), 0.2)
    assert env.streams["rgb"].shape == (120, 160, 3) and env.streams["tactile"].shape == (75, 100, 3)
    assert sim.make(task).streams["rgb"].shape == (480, 640, 3)


def test_pouring_mass_conservation_and_events():
    env, info, log = run_expert("pouring", 1)
    for _, inf in log:
        t = inf["truth"]
        assert t["source_mass_g"] + t["poured_mass_g"] + t["spilled_mass_g"] == pytest.approx(90.0)
    events = [e for _, inf in log for e in inf["truth"]["events"]]
    assert [n for n, _ in events] == ["flow_start", "return_start", "flow_stop"]
    assert events[0][1] < events[1][1] and events[0][1] < events[2][1]
    stages = [inf["truth"]["stage"] for _, inf in log]
    assert stages == sorted(stages) and set(stages) == {0, 1, 2, 3}


def test_one_tilt_back_step_that_stops_the_stream_does_not_end_the_pour():
    env = sim.make("pouring", sensors=NONE)
    obs, info = env.reset(1), None
    expert = env.expert(1)
    while expert.phase != "hold" or expert.since_tilt < 3:      # the expert's pour, up to a few steps of holding
        obs, _, term, _, info = env.step(env.move_for(expert.act(obs, info)))
    up, down, hold = (env.move_for(s) for s in (np.eye(4)[3], -np.eye(4)[3], np.zeros(4)))
    _, _, term, _, info = env.step(up)
    for _ in range(6):                                           # one step back: the stream stops, 1.2 s of it
        _, _, term, _, info = env.step(hold)
        assert not term
    assert "flow_stop" in env.fired and not env.moving.any()     # what used to end the episode here
    held = info["truth"]["source_mass_g"]
    for _ in range(2):
        env.step(down)
    for _ in range(4):
        _, _, term, _, info = env.step(hold)
    assert not term and info["truth"]["source_mass_g"] < held    # tilted forward again: it pours on
    for n in range(1, 30):
        _, _, term, _, info = env.step(up)
        if term:
            break
    assert term and n >= 2                                       # a real tilt back ends it


def test_peg_events_in_order():
    env, info, log = run_expert("peg_insertion", 2)
    events = [e for _, inf in log for e in inf["truth"]["events"]]
    assert [n for n, _ in events] == ["key_contact", "key_aligned", "peg_bottom"]
    assert [t for _, t in events] == sorted(t for _, t in events)
    stages = [inf["truth"]["stage"] for _, inf in log]
    assert stages == sorted(stages) and set(stages) == {0, 1, 2}
    assert info["success"]


def _expert_infos(args):
    task, seed, params = args
    env, info, log = run_expert(task, seed, **params)
    return info, [inf for _, inf in log]


def run_experts(task, seeds, params=None, **common):
    """The expert's runs on two cores: [(final info, every step's info)] in the order of `seeds`; `params`, when
    given, holds each run's own settings (one per seed), added to `common`."""
    params = params or [{}] * len(seeds)
    with ProcessPoolExecutor(2) as pool:
        return list(pool.map(_expert_infos, [(task, s, {**common, **p}) for s, p in zip(seeds, params)]))


def test_pouring_expert_accuracy():
    """The scripted expert pours to within a few grams in every setting (3 seeds each, measured 3.0, 2.3, 3.0 and
    1.8 g; the docs' figures (Benchmarks) are over 10: 1.65-2.70 g per setting)."""
    settings, seeds = [(90, 40), (90, 60), (120, 40), (120, 60)], 3
    runs = [(s, {"initial_mass_g": i, "target_mass_g": t}) for i, t in settings for s in range(seeds)]
    results = run_experts("pouring", [s for s, _ in runs], [p for _, p in runs])
    errors = np.array([info["error_g"] for info, _ in results])
    per_setting = errors.reshape(len(settings), seeds).mean(axis=1)
    assert errors.mean() <= 3.0 and per_setting.max() <= 3.5, dict(zip(settings, per_setting))


def test_peg_expert_success():
    ok = [info["success"] for info, _ in run_experts("peg_insertion", range(20))]
    assert np.mean(ok) >= 0.95


def test_camera_blind_to_poured_mass():
    cfg = sim.SensorConfig(enabled=("rgb",), **SMALL)
    a, b = sim.make("pouring", sensors=cfg), sim.make("pouring", sensors=cfg)
    a.reset(4), b.reset(4)
    tx = b.tx
    for i, bead in enumerate(b.beads[-40:]):            # teleport 20 g from the source into the target cup
        bead.body.position = (tx - 3 + 0.4 * (i % 15), 2.0 + 0.4 * (i // 15))
        bead.body.velocity = (0, 0)
    for _ in range(5):
        oa, *_ = a.step(np.zeros(4))
        ob, _, _, _, ib = b.step(np.zeros(4))
    assert ib["truth"]["poured_mass_g"] == pytest.approx(20.0)
    fa, fb = oa["samples"]["rgb"][-1][1], ob["samples"]["rgb"][-1][1]
    assert np.abs(fa.astype(int) - fb.astype(int)).mean() < 0.5


def test_sound_rises_when_beads_flow():
    env, info, log = run_expert("pouring", 5, sensors=sim.SensorConfig(enabled=("audio",)))
    fs = env.fired["flow_start"]
    energy = {"before": [], "during": []}
    for obs, _ in log:
        (t, chunk), = obs["samples"]["audio"]
        rms = float(np.sqrt(np.mean(chunk.astype(float) ** 2)))
        if t + 0.2 < fs - 1.0:
            energy["before"].append(rms)
        elif fs + 0.4 < t < env.fired["return_start"]:
            energy["during"].append(rms)
    assert np.mean(energy["during"]) > 2 * np.mean(energy["before"])


def test_tactile_changes_when_key_aligns():
    env, info, log = run_expert("peg_insertion", 6, sensors=sim.SensorConfig(enabled=("tactile",), **SMALL))
    frames = [(t, v) for obs, _ in log for t, v in obs["samples"]["tactile"]]
    ta = env.fired["key_aligned"]
    before = [v for t, v in frames if ta - 0.6 < t < ta][-1].astype(int)
    after = [v for t, v in frames if ta + 0.1 < t < ta + 0.5 and t < env.fired["peg_bottom"]]
    free = [v for t, v in frames if t < env.fired["key_contact"] - 0.5][-1].astype(int)
    assert np.abs(before - free).mean() > 2.0                       # blocking shows as shear
    assert np.abs(after[-1].astype(int) - before).mean() > 2.0      # and is released once aligned


def test_peg_drops_when_the_key_meets_the_keyway_in_every_demonstration():
    """The expert presses the key onto the shoulder before it turns, so the gel's spring drops the peg when the key
    meets the keyway: the moment to insert shows in touch and camera (pressing lightly, it dropped 0.04 cm)."""
    for seed, (info, log) in enumerate(run_experts("peg_insertion", range(8))):
        tip_z = [inf["truth"]["peg_tip_m"][2] for inf in log]
        k = next(i for i, inf in enumerate(log) if inf["truth"]["stage"] == 2)   # the step the key aligned
        assert all(inf["truth"]["key_force_n"] >= 2.0 for inf in log[k - 3:k]), seed
        assert 100 * (tip_z[k - 1] - tip_z[k + 1]) >= 0.4, seed   # cm, before any further push has landed
        assert info["success"]


def _landings_beside_the_hole(log):
    """Steps at which the peg rests on the base's top more than the chamfer's reach (0.6 cm) off the hole in x."""
    out = []
    for i, inf in enumerate(log):
        tip, base = inf["truth"]["peg_tip_m"], inf["truth"]["base_m"]
        if tip[2] > base[2] - 0.001 and tip[2] < base[2] + 0.002 and abs(tip[0] - base[0]) > 0.006:
            out.append(i)
    return out


def test_peg_expert_recovers_from_a_misjudged_alignment():
    """recover_p: some demonstrations land beside the hole and slide the peg over until the chamfer takes it, so a
    policy sees how to recover from its own misalignment; with recover_p=0 no demonstration lands beside it."""
    for seed, (info, log) in enumerate(run_experts("peg_insertion", range(6), recover_p=1.0)):
        landed = _landings_beside_the_hole(log)
        assert landed, seed                                     # it misjudged and touched down beside the hole
        dx = [abs(inf["truth"]["peg_tip_m"][0] - inf["truth"]["base_m"][0]) for inf in log]
        assert dx[landed[-1] + 1] < dx[landed[0]] - 0.002, seed   # it slid towards the hole on the top
        assert info["success"], seed
    for seed, (info, log) in enumerate(run_experts("peg_insertion", range(6), recover_p=0.0)):
        assert not _landings_beside_the_hole(log) and info["success"], seed


def test_peg_arm_stays_in_its_workspace_and_in_view():
    """A policy that keeps moving one way (measured: -y for 387 steps) meets the arm's reach, and every camera still
    renders (it used to fail in OpenCV once the arm passed the depth camera)."""
    env = sim.make("peg_insertion", sensors=sim.SensorConfig(enabled=("rgb", "depth"), **SMALL))
    env.reset(0)
    for signs in ([0, -1, 0, 0], [-1, 0, 0, 0], [0, 1, 0, 0], [1, 0, 0, 0]):
        for _ in range(120):
            obs, *_ = env.step(env.move_for(np.array(signs)))
        assert abs(env.gy) <= 13.0 and abs(env.g[0]) <= 27.0
        assert obs["samples"]["depth"] and obs["samples"]["rgb"]


def test_peg_lowered_beside_the_base_is_not_inserted():
    """Down to the table beside the base is as low as the hole's bottom; only the hole counts."""
    env = sim.make("peg_insertion", sensors=NONE)
    env.reset(0)
    env.g[0], env.gy = env.bx - 8.0, env.by            # 8 cm left of the hole: past the base's 6 cm half-width
    env.peg.position = (env.g[0], env.g[1] - 8.0)
    for _ in range(80):
        _, _, term, _, info = env.step(env.move_for(np.array([0, 0, -1, 0])))
    assert info["truth"]["peg_tip_m"][2] < 0.011 and not term and not info["success"]


@pytest.mark.parametrize("dy_cm,enters", [(0.5, True), (-0.5, True), (0.75, False)])
def test_peg_hole_admits_its_chamfer_in_y_as_in_x(dy_cm, enters):
    """Clearance plus chamfer (0.6 cm) admits the peg in y as in x; inside, the walls hold it within the clearance."""
    env = sim.make("peg_insertion", sensors=NONE)
    env.reset(0)
    env.g[0], env.gy = env.bx, env.by + dy_cm          # above the hole in x, off in y
    env.peg.position = (env.g[0], env.g[1] - 8.0)
    for _ in range(60):
        _, _, term, _, info = env.step(env.move_for(np.array([0, 0, -1, 0])))
        if term:
            break
    depth = info["truth"]["insertion_depth_m"]
    assert (depth > 0.01) == enters, depth
    if enters:
        assert abs(env.gy - env.by) <= 0.1 + 1e-9


@pytest.mark.parametrize("axis", ["x", "y"])
@pytest.mark.parametrize("chamfer_cm,enters", [(0.5, True), (0.25, False)])
def test_peg_chamfer_sets_how_far_off_the_peg_slides_in(chamfer_cm, enters, axis):
    """0.45 cm off in x or in y the default bevel (0.5 cm) guides the peg in; half of it leaves the peg on the
    base's top: the y tolerance follows the chamfer as x does."""
    env = sim.make("peg_insertion", sensors=NONE, chamfer_cm=chamfer_cm)
    env.reset(0)
    env.g[0], env.gy = env.bx + 0.45 * (axis == "x"), env.by + 0.45 * (axis == "y")
    env.peg.position = (env.g[0], env.g[1] - 8.0)
    for _ in range(60):
        _, _, term, _, info = env.step(env.move_for(np.array([0, 0, -1, 0])))
        if term:
            break
    assert (info["truth"]["insertion_depth_m"] > 0.01) == enters, info["truth"]["insertion_depth_m"]


def test_unknown_param_and_distractors():
    with pytest.raises(TypeError):
        sim.make("pouring", bogus=1)
    cfg = sim.SensorConfig(enabled=("rgb",), **SMALL)
    for task in sim.TASKS:
        plain = sim.make(task, sensors=cfg).reset(0)["samples"]["rgb"][0][1]
        for d in ("color", "clutter"):
            img = sim.make(task, sensors=cfg, distractor=d).reset(0)["samples"]["rgb"][0][1]
            assert np.abs(img.astype(int) - plain).mean() > 0.3, (task, d)


@pytest.mark.parametrize("task,rule", [("pouring", ("-phi", "hold", "+phi")), ("peg_insertion", ("+phi", "-z"))])
def test_paper_rule_labels_follow_physics_stages(task, rule):
    """The expert acts like the paper's demonstrators, so its paper-rule labels match the physics' stages."""
    env = sim.make(task, sensors=NONE)
    obs, info = env.reset(7), None
    expert, names, truth = env.expert(7), {tuple(v): k for k, v in env.sign_patterns().items()}, []
    labels, k, tilt = [], 0, []
    while (signs := expert.act(obs, info)) is not None:
        truth.append(env.info()["truth"]["stage"])          # the stage in which the action is chosen
        name = names[tuple(np.sign(signs))]
        k += k < len(rule) and name == rule[k]
        labels.append(k)
        tilt.append((name, "flow_start" in env.fired))
        obs, _, term, trunc, info = env.step(env.move_for(signs))
        if term or trunc:
            break
    assert np.mean(np.array(labels) == np.array(truth)) >= 0.9
    if task == "pouring":   # one unbroken -phi run from the first tilt until the beads flow
        first = [n for n, _ in tilt].index("-phi")
        assert {n for n, flowing in tilt[first:] if not flowing} == {"-phi"}


def test_peg_depth_camera_shows_the_lateral_offset_as_position():
    """The depth camera faces the base along x: a y step moves the peg across its image by ~0.86 px at 160 px
    (28 cm across), where a side view showed it only as 3.75 mm of depth."""
    env = sim.make("peg_insertion", sensors=sim.SensorConfig(enabled=("depth",), **SMALL), expert_noise=0.0)
    env.reset(0)

    def peg_columns():
        d = env.render("depth").astype(int)
        near = d[:40] < 1400                                       # peg and arm against the far wall, above the base
        cols = np.flatnonzero(near.any(0))
        return cols.mean()
    c0 = peg_columns()
    y_step = env.scale[0] * env.step_sizes[1] * 100                  # cm
    for _ in range(12):
        env.step(env.move_for(np.array([0, 1.0, 0, 0])))
    shift = peg_columns() - c0
    from sim.peg import CAM_D
    perspective = CAM_D / (CAM_D + env.peg.position.x - env.bx)       # nearer than the base looks bigger
    assert abs(shift - 12 * y_step * 160 / 28 * perspective) < 1.5
