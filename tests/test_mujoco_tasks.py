"""The MuJoCo tasks: planning functions equal the environments, exact snapshots, FK, CLI smoke runs, video.

Skipped as a whole where the ``mujoco`` extra is not installed
(``tests/test_mujoco_optional.py`` covers that case).
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
import types

import numpy as np
import pytest
import torch

mujoco = pytest.importorskip("mujoco")

from mbexplore.config import ConfigError, load_config  # noqa: E402
from mbexplore.tasks import get_task  # noqa: E402

TASKS = ("halfcheetah", "walker2d", "reacher")
VARIANTS = ("halfcheetah:velocity_2", "halfcheetah:velocity_4", "halfcheetah:velocity_8",
            "halfcheetah:velocity_2.5", "walker2d:backwards")
SHAPES = {"halfcheetah": (18, 6), "walker2d": (17, 6), "reacher": (17, 7)}


def _random_actions(env, rng):
    return rng.uniform(env.action_space.low, env.action_space.high).astype(np.float32)


def _planning_view(task, action, next_obs):
    a, s = torch.as_tensor(action)[None], torch.as_tensor(next_obs)[None]
    reward, terminated = task.reward_fn(a, s), task.termination_fn(a, s)
    assert reward.shape == (1, 1) and terminated.shape == (1, 1) and terminated.dtype == torch.bool
    return float(reward), bool(terminated)


@pytest.mark.parametrize("name", TASKS + VARIANTS)
def test_planning_reward_and_termination_equal_the_environment(name):
    """200 random steps: the planner's torch reward and termination on (a, s') are what the env returned."""
    task = get_task(name, 1000)
    obs_dim, action_dim = SHAPES[name.partition(":")[0]]
    assert (task.obs_dim, task.action_dim) == (obs_dim, action_dim)
    env = task.make_env()
    assert env.observation_space.shape == (obs_dim,) and env.action_space.shape == (action_dim,)
    obs, _ = env.reset(seed=1)
    rng = np.random.default_rng(0)
    worst, terminations = 0.0, 0
    for _ in range(200):
        action = _random_actions(env, rng)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        assert next_obs.dtype == np.float32 and next_obs.shape == (obs_dim,)
        planned_reward, planned_terminated = _planning_view(task, action, next_obs)
        worst = max(worst, abs(planned_reward - reward))
        assert planned_terminated == terminated
        terminations += terminated
        obs = next_obs
        if terminated or truncated:
            obs, _ = env.reset()
    assert worst < 1e-5, worst
    if name.startswith("walker2d"):
        assert terminations > 0  # the termination check saw both outcomes


def test_reward_variants_by_name():
    cheetah = get_task("halfcheetah", 1000)
    assert list(cheetah.reward_variants) == ["velocity_2", "velocity_4", "velocity_8"]
    assert "velocity_3.25" in cheetah.reward_variants and "velocity_x" not in cheetah.reward_variants
    s = torch.zeros(2, 18)
    s[:, 0] = torch.tensor([4.0, 1.0])
    a = torch.zeros(2, 6)
    torch.testing.assert_close(cheetah.reward("velocity_4")(a, s), torch.tensor([[10.0], [10.0 * float(np.exp(-0.9))]]))
    assert cheetah.reward() is cheetah.reward_fn
    walker = get_task("walker2d", 1000)
    s = torch.zeros(1, 17)
    s[0, 8] = 2.0
    assert float(walker.reward("backwards")(torch.ones(1, 6), s)) == pytest.approx(-2.0 + 1.0 - 0.006)
    trained = get_task("walker2d:backwards", 1000)
    assert trained.name == "walker2d:backwards" and trained.termination_fn is walker.termination_fn
    for bad in ("halfcheetah:velocity_fast", "walker2d:sideways", "reacher:velocity_2"):
        with pytest.raises(ConfigError, match="unknown reward variant"):
            get_task(bad, 100)


def test_halfcheetah_observation_and_model_input():
    """obs = [root velocity over the step, qpos[1:], qvel]; the model sees sin/cos of the angle, not obs[0]."""
    task = get_task("halfcheetah", 1000)
    assert task.no_delta_dims == (0,) and task.model_input_obs_dim == 18
    env = task.make_env()
    obs, _ = env.reset(seed=0)
    sim = env.unwrapped
    assert obs[0] == 0.0
    x_before = float(sim.data.qpos[0])
    obs, *_ = env.step(np.full(6, 0.5, dtype=np.float32))
    assert obs[0] == np.float32((sim.data.qpos[0] - x_before) / sim.dt)
    np.testing.assert_array_equal(obs[1:9], sim.data.qpos[1:].astype(np.float32))
    np.testing.assert_array_equal(obs[9:], sim.data.qvel.astype(np.float32))
    features = task.obs_to_model_input(torch.as_tensor(obs)[None])[0]
    torch.testing.assert_close(features[1:3], torch.tensor([np.sin(obs[2]), np.cos(obs[2])]))
    torch.testing.assert_close(features[3:], torch.as_tensor(obs[3:]))
    assert features[0] == obs[1]


def test_halfcheetah_dynamics_are_gymnasiums(tmp_path, monkeypatch):
    """Loading the asset without the deprecated settotalmass gives HalfCheetah-v5's exact dynamics."""
    from gymnasium.envs.mujoco.half_cheetah_v5 import HalfCheetahEnv

    monkeypatch.chdir(tmp_path)  # MuJoCo 4 logs the deprecation of the original asset to the cwd
    reference = HalfCheetahEnv()
    ours = get_task("halfcheetah", 1000).make_env().unwrapped
    assert ours.model.stat.meaninertia == reference.model.stat.meaninertia
    np.testing.assert_array_equal(ours.model.body_mass, reference.model.body_mass)
    reference.reset(seed=0)
    ours.reset(seed=0)
    ours.set_state(reference.data.qpos.copy(), reference.data.qvel.copy())
    rng = np.random.default_rng(1)
    for _ in range(100):
        action = rng.uniform(-1, 1, 6)
        reference.step(action)
        ours.step(action)
    np.testing.assert_array_equal(ours.data.qpos, reference.data.qpos)


def test_walker2d_is_gymnasiums_observation():
    task = get_task("walker2d", 1000)
    assert task.no_delta_dims == (0,)
    env = task.make_env()
    obs, _ = env.reset(seed=0)
    sim = env.unwrapped
    obs, *_ = env.step(np.zeros(6, dtype=np.float32))
    expected = np.concatenate([sim.data.qpos[1:], np.clip(sim.data.qvel, -10, 10)]).astype(np.float32)
    np.testing.assert_array_equal(obs, expected)


def test_walker2d_runs_the_model_of_the_thesiss_walker2d_v2():
    """The thesis ran gym's Walker2d-v2, whose right foot has friction 0.9 (v5's model: 1.9)."""
    sim = get_task("walker2d", 1000).make_env().unwrapped
    friction = {name: float(sim.model.geom(name).friction[0]) for name in ("foot_geom", "foot_left_geom")}
    assert friction == {"foot_geom": 0.9, "foot_left_geom": 1.9}


def test_a_walker2d_run_begun_on_the_v5_model_is_not_resumed_on_another(tmp_path):
    from mbexplore.tasks.mujoco_support import load_mujoco_env_state, save_mujoco_env_state

    task = get_task("walker2d", 1000)
    env = task.make_env()
    env.reset(seed=0)
    state = save_mujoco_env_state(env)
    assert state["extra"] == {"model_file": "walker2d.xml"}
    load_mujoco_env_state(task.make_env(), state)  # the same model: goes on
    del state["extra"]["model_file"]  # as a checkpoint from before the model file was recorded
    with pytest.raises(RuntimeError, match=r"began on gymnasium's walker2d_v5.xml model and this mbexplore "
                                           r"simulates walker2d.xml"):
        load_mujoco_env_state(task.make_env(), state)


def test_reacher_forward_kinematics_match_mujoco():
    """The torch end effector equals MuJoCo's site position on random configurations (1e-5)."""
    from mbexplore.tasks.reacher import end_effector

    env = get_task("reacher", 150).make_env().unwrapped
    model, data = env.model, env.data
    site = model.site("end_effector").id
    rng = np.random.default_rng(0)
    angles = rng.uniform(-np.pi, np.pi, size=(1000, 7))
    expected = np.empty((len(angles), 3))
    for i, q in enumerate(angles):
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        expected[i] = data.site_xpos[site]
    err64 = np.abs(end_effector(torch.as_tensor(angles)).numpy() - expected).max()
    err32 = np.abs(end_effector(torch.as_tensor(angles, dtype=torch.float32)).double().numpy() - expected).max()
    print(f"reacher FK max abs error: float64 {err64:.2e} m, float32 {err32:.2e} m")
    assert err64 < 1e-5 and err32 < 1e-5


def _sphere(r):
    return 4 / 3 * np.pi * r**3


def _capsule(length, r):
    return np.pi * r**2 * length + _sphere(r)


# PETS reacher3d's links, from its geometry: (body, volume of its geoms in m^3), all at density 1000.
_FINGER_SEGMENT = np.hypot(0.09137, 0.00495)
REACHER3D_VOLUMES = {
    "r_shoulder_pan_link": 2 * _sphere(0.05) + 2 * _sphere(0.03) + _capsule(0.6, 0.1),
    "r_shoulder_lift_link": _capsule(0.2, 0.1),
    "r_upper_arm_roll_link": _capsule(0.2, 0.02),
    "r_upper_arm_link": _capsule(0.4, 0.06),
    "r_elbow_flex_link": _capsule(0.04, 0.06),
    "r_forearm_roll_link": _capsule(0.2, 0.02),
    "r_forearm_link": _capsule(0.321, 0.05),
    "r_wrist_flex_link": _capsule(0.04, 0.01),
    "r_wrist_roll_link": _capsule(0.04, 0.01),
    "r_gripper_palm_link": _capsule(0.04, 0.05),
    "r_gripper_l_finger_link": _capsule(_FINGER_SEGMENT, 0.01),
    "r_gripper_l_finger_tip_link": _capsule(0.09137, 0.01),
    "r_gripper_r_finger_link": _capsule(_FINGER_SEGMENT, 0.01),
    "r_gripper_r_finger_tip_link": _capsule(0.09137, 0.01),
}


def test_reacher_arm_has_the_mass_of_pets_reacher3d():
    """The arm the thesis ran (46 kg at MuJoCo's default density), not the Pusher's lighter one
    (density 300, another hand): every link's mass is 1000 kg/m^3 times its geoms' volume."""
    model = get_task("reacher", 150).make_env().unwrapped.model
    arm = [model.body(i).name for i in range(model.nbody) if model.body(i).name not in ("world", "goal")]
    assert sorted(arm) == sorted(REACHER3D_VOLUMES)
    for name, volume in REACHER3D_VOLUMES.items():
        assert model.body(name).mass[0] == pytest.approx(1000 * volume, rel=1e-9), name
    assert sum(model.body(name).mass[0] for name in arm) == pytest.approx(46.19, abs=0.01)
    # The joints' inertia at rest: the shoulder pan sees the whole arm (about 3.57 kg m^2).
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    inertia = np.zeros((model.nv, model.nv))
    if hasattr(data, "qM"):  # MuJoCo < 4: mj_fullM(m, dst, qM)
        mujoco.mj_fullM(model, inertia, data.qM)
    else:
        mujoco.mj_fullM(model, data, inertia)
    assert inertia[0, 0] > 3.5 and inertia[0, 0] > inertia[1, 1] > inertia[3, 3]


def test_reacher_goal_is_new_each_episode_and_in_the_state():
    task = get_task("reacher", 5)
    assert task.no_delta_dims == (0,)
    env = task.make_env()
    goals = []
    obs, _ = env.reset(seed=3)
    for _ in range(3):
        goal = obs[7:10]
        np.testing.assert_array_equal(goal, env.unwrapped.data.mocap_pos[0].astype(np.float32))
        np.testing.assert_array_equal(obs[:7], 0.0)
        for _ in range(5):
            obs, _, terminated, truncated, _ = env.step(np.zeros(7, dtype=np.float32))
            np.testing.assert_array_equal(obs[7:10], goal)  # the goal stays for the episode
        assert truncated and not terminated
        goals.append(goal)
        obs, _ = env.reset()
    assert len({tuple(g) for g in goals}) == 3


def _roll(env, actions):
    observations = []
    for action in actions:
        obs, reward, terminated, truncated, _ = env.step(action)
        observations.append(np.append(obs, reward))
        if terminated or truncated:
            obs, _ = env.reset()  # resets draw from np_random and restart the TimeLimit
            observations.append(np.append(obs, 0.0))
    return np.stack(observations)


@pytest.mark.parametrize("name", TASKS)
def test_env_snapshot_resumes_bit_for_bit(name):
    """save -> k steps -> load (into the same env, and into a fresh one) -> the same k steps, bit for bit."""
    task = get_task(name, 7)
    env = task.make_env()
    env.reset(seed=5)
    rng = np.random.default_rng(2)
    _roll(env, [_random_actions(env, rng) for _ in range(4)])
    state = task.save_env_state(env)
    actions = [_random_actions(env, rng) for _ in range(25)]  # crosses several resets
    first = _roll(env, actions)
    again = _roll(task.load_env_state(env, state), actions)
    fresh = _roll(task.load_env_state(task.make_env(), state), actions)
    np.testing.assert_array_equal(first, again)
    np.testing.assert_array_equal(first, fresh)


# ---------------------------------------------------------------- end to end, through the CLI


@pytest.fixture
def cli():
    """The real command line in a subprocess, on one thread: these models are tiny, and two
    OpenMP threads on a loaded 2-core machine run several times slower than one."""

    def run(*args: str, cwd=None) -> subprocess.CompletedProcess:
        env = dict(os.environ, PYTHONHASHSEED="0", OMP_NUM_THREADS="1")
        return subprocess.run([sys.executable, "-m", "mbexplore", *args], cwd=cwd, env=env,
                              capture_output=True, text=True, timeout=600)

    return run


@pytest.fixture
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


SMOKE = ["--preset", "tiny", "--quiet", "--steps", "200", "train.trial_length=50"]
SMOKE_CASES = [(name, "pets") for name in TASKS + VARIANTS] + [
    (task, agent) for task in TASKS for agent in ("explore-random", "explore-policy")
]


@pytest.mark.parametrize(("name", "agent"), SMOKE_CASES)
def test_cli_smoke_run(cli, tmp_path, name, agent):
    """A tiny run of every task and variant (and of both exploration agents on every task)
    finishes and logs its episodes."""
    out = tmp_path / "run"
    result = cli("train", name, "--agent", agent, *SMOKE, "--out", str(out), cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert json.loads((out / "status.json").read_text())["status"] == "finished"
    with open(out / "results.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) >= 3 and int(rows[-1]["env_step"]) <= 200
    assert all(np.isfinite(float(r["episode_reward"])) for r in rows)
    assert (out / "checkpoints" / "model_00000200.pt").exists()
    assert "task: " + name in (out / "config.yaml").read_text().replace("'", "")
    if agent != "pets":
        with open(out / "uncertainty.csv") as f:
            trainings = list(csv.DictReader(f))
        assert len(trainings) >= 2 and all(0 <= float(r["epsilon"]) <= 1 for r in trainings)
        assert int(rows[-1]["uncertainty_env_steps"]) > 0
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()


def test_cli_unknown_variant_is_one_line_and_no_run_dir(cli, tmp_path):
    result = cli("train", "halfcheetah:velocity_fast", "--preset", "tiny", "--quiet", cwd=tmp_path)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "unknown reward variant 'velocity_fast'" in lines[0] and "velocity_<v>" in lines[0]
    assert not (tmp_path / "runs").exists()


def test_exploration_run_resumes_exactly(tmp_path, one_thread):
    """An explore-random reacher run (two envs, goals, D_unc) stopped and resumed equals the uninterrupted one."""
    from mbexplore.runner.api import resume_run, start_run

    config = load_config("reacher", "explore-random", preset="tiny",
                         overrides=["train.num_steps=70", "train.trial_length=20", "train.freq_model_checkpoint=20"])
    start_run(config, tmp_path / "whole").run(progress=False)
    start_run(config, tmp_path / "cut").run(progress=False, until=55)  # paused mid-trial, between checkpoints
    resume_run(tmp_path / "cut").run(progress=False)
    for log in ("results.csv", "uncertainty.csv"):
        with open(tmp_path / "whole" / log) as f:
            whole = [{k: v for k, v in row.items() if k != "wall_time"} for row in csv.DictReader(f)]
        with open(tmp_path / "cut" / log) as f:
            cut = [{k: v for k, v in row.items() if k != "wall_time"} for row in csv.DictReader(f)]
        assert whole == cut and len(whole) >= 2, log


def test_tasks_command_lists_mujoco_tasks(cli):
    result = cli("tasks")
    assert result.returncode == 0, result.stderr
    for fragment in ("halfcheetah:", "walker2d:", "reacher:", "velocity_2, velocity_4, velocity_8", "backwards"):
        assert fragment in result.stdout
    assert "needs: pip install" not in result.stdout


# ---------------------------------------------------------------- video


@pytest.fixture(scope="module")
def trained_cheetah(tmp_path_factory):
    from mbexplore.runner.api import start_run

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        path = tmp_path_factory.mktemp("video") / "run"
        config = load_config("halfcheetah", "pets", preset="tiny",
                             overrides=["train.num_steps=60", "train.trial_length=30", "train.freq_model_checkpoint=30"])
        start_run(config, path).run(progress=False)
    finally:
        torch.set_num_threads(threads)
    return path


def test_video_of_a_checkpoint(cli, trained_cheetah, tmp_path, monkeypatch):
    from mbexplore.render import VideoError, select_gl_backend

    pytest.importorskip("imageio_ffmpeg")
    for key in ("MUJOCO_GL", "PYOPENGL_PLATFORM"):  # select_gl_backend sets them: restored after the test
        monkeypatch.setenv(key, os.environ[key]) if key in os.environ else monkeypatch.delenv(key, raising=False)
    try:
        select_gl_backend()
    except VideoError as err:
        pytest.skip(str(err))
    import imageio.v2 as imageio

    out = tmp_path / "cheetah.mp4"
    result = cli("video", str(trained_cheetah), "--checkpoint", "30", "--variant", "velocity_2", "--out", str(out), cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert "wrote" in result.stdout
    frames = [frame for frame in imageio.get_reader(str(out), format="ffmpeg")]  # (list() asks its inf length)
    assert len(frames) == 31 and frames[0].ndim == 3 and frames[0].std() > 0  # reset frame + 30 steps


@pytest.mark.parametrize(
    ("setup", "fragment"),
    [
        ("missing", "is not a run directory"),
        ("cartpole", "has no renderer"),
        ("no_checkpoint", "has no model checkpoints"),
        ("bad_step", "no checkpoint at step 7"),
        ("broken_checkpoint", "cannot load the model checkpoint"),
        ("checkpoint_word", "--checkpoint must be a step number or final, got 'latest'"),
        ("no_episodes", "--episodes must be at least 1, got 0"),
        ("negative_seed", "--seed must be >= 0, got -1"),
        ("out_without_suffix", "the file must end in .mp4"),
        ("out_is_a_folder", "is a folder; name a file in it"),
        ("out_under_a_file", "is a file, not a folder"),
    ],
)
def test_video_errors_are_one_line(cli, tmp_path, trained_cheetah, setup, fragment):
    run = tmp_path / "run"
    args = []
    if setup == "cartpole":
        (run / "checkpoints").mkdir(parents=True)
        (run / "config.yaml").write_text(load_config("cartpole").to_yaml())
        (run / "checkpoints" / "model_00000010.pt").write_bytes(b"")
    elif setup == "no_checkpoint":
        run.mkdir()
        (run / "config.yaml").write_text((trained_cheetah / "config.yaml").read_text())
    elif setup == "bad_step":
        run, args = trained_cheetah, ["--checkpoint", "7"]
    elif setup == "checkpoint_word":
        run, args = trained_cheetah, ["--checkpoint", "latest"]
    elif setup == "no_episodes":
        run, args = trained_cheetah, ["--episodes", "0"]
    elif setup == "negative_seed":
        run, args = trained_cheetah, ["--seed", "-1"]
    elif setup == "out_without_suffix":
        run, args = trained_cheetah, ["--out", str(tmp_path / "clip")]
    elif setup == "out_is_a_folder":
        (tmp_path / "clips.mp4").mkdir()
        run, args = trained_cheetah, ["--out", str(tmp_path / "clips.mp4")]
    elif setup == "out_under_a_file":
        (tmp_path / "afile").write_text("")
        run, args = trained_cheetah, ["--out", str(tmp_path / "afile" / "x.mp4")]
    elif setup == "broken_checkpoint":  # a copy cut short
        (run / "checkpoints").mkdir(parents=True)
        (run / "config.yaml").write_text((trained_cheetah / "config.yaml").read_text())
        whole = (trained_cheetah / "checkpoints" / "model_00000030.pt").read_bytes()
        (run / "checkpoints" / "model_00000030.pt").write_bytes(whole[: len(whole) // 2])
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    result = cli("video", str(run), *args, cwd=tmp_path)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and fragment in lines[0], result.stderr
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before  # nothing written


class _FakeVideoEnv:
    """Just enough of an environment for render._write_episodes; fails at step ``fail_at``."""

    def __init__(self, fail_at=None):
        self.unwrapped = self
        self.metadata = {"render_fps": 10}
        self.fail_at, self.t = fail_at, 0

    def reset(self, seed=None):
        self.t = 0
        return np.zeros(2), {}

    def render(self):
        return np.zeros((8, 8, 3), dtype=np.uint8)

    def step(self, action):
        self.t += 1
        if self.t == self.fail_at:
            raise KeyboardInterrupt
        return np.zeros(2), 1.0, False, self.t == 3, {}


class _FakeImageio:
    @staticmethod
    def get_writer(path, fps, macro_block_size):
        class Writer:
            def __enter__(self):
                self.handle = open(path, "wb")
                return self

            def append_data(self, frame):
                self.handle.write(frame.tobytes())

            def __exit__(self, *exc):
                self.handle.close()

        return Writer()


def test_a_video_is_renamed_into_place_only_when_every_episode_is_written(tmp_path):
    """Frames go to a hidden partial file beside the mp4: an interrupted video leaves neither a
    truncated mp4 nor the partial file; a finished one is the mp4 alone."""
    from mbexplore.render import _write_episodes

    agent = types.SimpleNamespace(reset=lambda: None, act=lambda obs: np.zeros(1))
    out = tmp_path / "videos" / "model.mp4"
    out.parent.mkdir()
    with pytest.raises(KeyboardInterrupt):
        _write_episodes(_FakeImageio, _FakeVideoEnv(fail_at=2), agent, out, episodes=2, seed=0)
    assert list(out.parent.iterdir()) == []
    assert _write_episodes(_FakeImageio, _FakeVideoEnv(), agent, out, episodes=2, seed=0) == [3.0, 3.0]
    assert [p.name for p in out.parent.iterdir()] == ["model.mp4"]
    assert out.stat().st_size == 2 * 4 * 8 * 8 * 3  # two episodes of a reset frame and three steps


def test_video_with_a_mujoco_gl_mujoco_does_not_know_is_one_line(cli, tmp_path, trained_cheetah, monkeypatch):
    """The same config error as training (MuJoCo's import refuses the value): one line, exit 2, no file."""
    monkeypatch.setenv("MUJOCO_GL", "no-such-backend")
    out = tmp_path / "cheetah.mp4"
    result = cli("video", str(trained_cheetah), "--out", str(out), cwd=tmp_path)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert "MUJOCO_GL='no-such-backend'" in lines[0] and "egl or osmesa" in lines[0]
    assert not out.exists()


def test_no_working_opengl_backend_says_what_to_install(monkeypatch):
    """Each candidate backend is probed in a subprocess; when none starts, the error names them and the fix."""
    from mbexplore.render import VideoError, select_gl_backend

    monkeypatch.setenv("MUJOCO_GL", "no-such-backend")
    with pytest.raises(VideoError) as caught:
        select_gl_backend()
    message = str(caught.value)
    assert "\n" not in message and "no headless OpenGL backend" in message and "no-such-backend" in message
    assert "install EGL or OSMesa" in message and "MUJOCO_GL" in message
    assert os.environ["MUJOCO_GL"] == "no-such-backend"  # nothing chosen behind the user's back


def test_training_with_a_mujoco_gl_mujoco_does_not_know_is_one_line(cli, tmp_path, monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "no-such-backend")
    result = cli("train", "halfcheetah", "--preset", "tiny", "--quiet", "--out", str(tmp_path / "run"), cwd=tmp_path)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert "MUJOCO_GL='no-such-backend'" in lines[0] and "egl or osmesa" in lines[0]
    assert not (tmp_path / "run").exists()


def test_evaluate_a_trained_cheetah_on_a_transfer_variant(cli, trained_cheetah, tmp_path):
    """`mbexplore evaluate --task velocity_2`: the checkpoint plans for, and is scored by, the
    velocity-tracking reward 10 exp(-0.3 |v - 2|) - 0.1 |a|^2 (positive per step unless |v - 2| > 9.4)."""
    run = tmp_path / "run"
    shutil.copytree(trained_cheetah, run)
    result = cli("evaluate", str(run), "--checkpoint", "30", "--task", "velocity_2", "--episodes", "1", "--quiet",
                 "--threads", "1", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    with open(run / "evaluation.csv") as f:
        rows = list(csv.DictReader(f))
    assert [(r["checkpoint"], r["task_variant"]) for r in rows] == [("30", "velocity_2")]
    steps = 30  # the run's trial length
    assert 0 < float(rows[0]["return"]) <= 10 * steps
