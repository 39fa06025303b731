"""cdrloa/VesselAvoid-v0: Gymnasium contract, the paper's observation, actions and episode
structure, determinism, feasibility of the paper scenario, and clear errors."""

from __future__ import annotations

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import cdrloa
from cdrloa.env import ACTIONS, PAPER_FEATURES, VesselAvoidEnv
from cdrloa.env.observation import ObservationConfig
from cdrloa.world.geometry import wrap_angle
from cdrloa.world.scenario import Obstacle, Scenario

ENV = cdrloa.ENV_ID
# every gym.make / VesselAvoidEnv here runs on the session's FMU, not build/Vessel.fmu
pytestmark = pytest.mark.usefixtures("library_fmu")

# around the right of the paper scenario's obstacle block, see cdrloa.world.scenario.paper_scenario
PAPER_WAYPOINTS = [(5.0, -1.5), (11.5, 3.0), (10.0, 8.0)]


def make(**kwargs):
    return gym.make(ENV, **kwargs)


@pytest.mark.parametrize("obs_mode", ["paper", "relative"])
@pytest.mark.parametrize("scenario", ["paper", "random"])
def test_env_checker_passes_without_warnings(obs_mode, scenario):
    env = make(obs_mode=obs_mode, scenario=scenario, render_mode="rgb_array")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped, skip_render_check=False)
    env.close()


def test_spaces_and_action_table():
    env = make()
    assert env.observation_space.shape == (4, 9) and env.observation_space.dtype == np.float32
    assert env.action_space == gym.spaces.Discrete(4)
    assert ACTIONS == ((1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0))
    assert PAPER_FEATURES == ("sigma", "u", "v", "r", "x", "y", "psi", "tau_u_prev", "tau_r_prev")
    env.reset(seed=0)
    taus = [env.step(a)[4] for a in (0, 1, 2, 3)]
    assert [(i["tau_u"], i["tau_r"]) for i in taus] == [(5, 5), (10, -5), (5, 5), (0, -5)]
    env.close()


def test_thrust_saturates_at_the_documented_range():
    env = make(thrust_range=(-10.0, 30.0))
    env.reset(seed=0)
    infos = [env.step(0)[4] for _ in range(8)]
    assert [i["tau_u"] for i in infos] == [5, 10, 15, 20, 25, 30, 30, 30]
    assert [i["thrust_saturated"] for i in infos] == [False] * 6 + [True] * 2
    infos = [env.step(3)[4] for _ in range(10)]
    assert infos[-1]["tau_u"] == -10.0 and infos[-1]["thrust_saturated"]
    env.close()


def test_stacking_is_newest_first_and_zero_padded():
    env = make()
    obs, info = env.reset(seed=0)
    start = env.unwrapped.scenario.start
    np.testing.assert_array_equal(obs[0], [0, 0, 0, 0, *start, 0, 0])
    assert np.all(obs[1:] == 0.0)  # T_p = 3 zero frames at the start (Algorithm 1, line 11)
    frames = [obs[0].copy()]
    for k, action in enumerate([0, 1, 0, 2, 3]):
        obs, *_ = env.step(action)
        frames.insert(0, obs[0].copy())
        expected = frames[:4] + [np.zeros(9)] * max(0, 4 - len(frames))
        np.testing.assert_array_equal(obs, np.array(expected, dtype=np.float32), f"step {k}")
    env.close()


def test_frame_layout_matches_the_plant_state():
    env = make(disturbance=True)
    env.reset(seed=0)
    for action in (0, 0, 1):
        obs, _, _, _, info = env.step(action)
    x, y, psi, u, v, r = env.unwrapped.plant.state
    expected = [info["sonar"], u, v, r, x, y, wrap_angle(psi), info["tau_u"], info["tau_r"]]
    np.testing.assert_allclose(obs[0], expected, rtol=1e-6)
    assert info["tau_u"] == 15.0 and info["tau_r"] == -5.0
    # the raw sensors and the speeds, so that nobody needs the plant itself
    assert info["sensors"].dtype == np.float64
    assert info["sensors"].tolist() == [info["sonar"], u, v, r, x, y, psi]
    assert (info["u"], info["v"]) == (u, v) and type(info["u"]) is float
    env.close()


def test_observation_config_is_the_env_settings():
    env = make(obs_mode="relative", n_beams=8, history=2, sonar_range=4, thrust_range=[-5, 20])
    inner = env.unwrapped
    config = inner.observation_config
    assert config == ObservationConfig(
        obs_mode="relative", n_beams=8, history=2, sonar_range=4.0, thrust_range=(-5.0, 20.0)
    )
    assert inner.features == config.features and inner.beam_angles is config.beam_angles
    assert (inner.sonar_range, inner.thrust_range, inner.history) == (4.0, (-5.0, 20.0), 2)
    low, high, scale = config.feature_bounds()
    assert env.observation_space.shape == (3, 8 + 8)
    np.testing.assert_array_equal(env.observation_space.low, np.tile(low, (3, 1)))
    np.testing.assert_array_equal(env.observation_space.high, np.tile(high, (3, 1)))
    np.testing.assert_array_equal(inner.observation_scale, scale)
    _, info = env.reset(seed=0)
    assert info["sensors"].shape == (config.n_sensors,) == (5 + 8,)
    env.close()


def test_episode_is_truncated_after_t_c_steps():
    env = make()
    env.reset(seed=0)
    for t in range(1, 51):
        _, _, terminated, truncated, info = env.step(t % 4)
        assert not terminated
        assert truncated == (t == 50)
    assert info["time"] == pytest.approx(25.0)
    env.close()


def test_reward_and_info_agree_with_the_terms():
    env = make(reward="comprehensive", reward_weights={"distance": -2.0})
    env.reset(seed=0)
    for action in (0, 0, 1, 0, 3):
        _, reward, _, _, info = env.step(action)
        terms, weights = info["reward_terms"], info["reward_weights"]
        assert weights == {"distance": -2.0, "obstacles": -30.0, "end": 30.0, "drift": -3.0}
        assert terms["distance"] == pytest.approx(info["distance_to_goal"])
        assert reward == pytest.approx(sum(w * terms[k] for k, w in weights.items()))
    env.close()


def blocking_scenario() -> Scenario:
    return Scenario("wall", (0.0, 0.0, 0.0), (12.0, 0.0), (Obstacle(4.0, 0.0),))


def waypoint_actions(env, waypoints, cruise: float, stop_when=lambda info: False) -> list[dict]:
    """A scripted controller over the four discrete actions: rudder toward the next waypoint,
    thrust held around a cruise level. Returns each step's info with the step's outcome."""
    inner, infos, wp = env.unwrapped, [], 0
    for _ in range(inner.max_steps):
        x, y, psi = inner.trajectory[-1]
        if wp < len(waypoints) - 1 and math.dist((x, y), waypoints[wp]) < 2.0:
            wp += 1
        gx, gy = waypoints[wp]
        port = wrap_angle(math.atan2(gy - y, gx - x) - psi) > 0
        more = infos[-1]["tau_u"] < cruise if infos else True
        action = (0 if port else 1) if more else (2 if port else 3)
        _, reward, terminated, truncated, info = env.step(action)
        infos.append(dict(info, reward=reward, terminated=terminated, truncated=truncated))
        if stop_when(info) or terminated or truncated:
            break
    return infos


@pytest.mark.parametrize("disturbance", [False, True])
def test_paper_scenario_is_feasible_within_t_c(disturbance):
    env = make(disturbance=disturbance)
    env.reset(seed=0)
    infos = waypoint_actions(env, PAPER_WAYPOINTS, cruise=15.0)
    reached = [i["step"] for i in infos if i["reached"]]
    assert reached and reached[0] <= 50
    assert not any(i["collided"] for i in infos)
    env.close()


def test_paper_scenario_blocks_the_straight_line():
    env = make()
    env.reset(seed=0)
    infos = waypoint_actions(env, [(10.0, 8.0)], cruise=15.0)
    assert any(i["collided"] for i in infos)
    env.close()


def test_collision_terminates_only_when_asked():
    for terminate in (False, True):
        env = make(scenario=blocking_scenario(), terminate_on_collision=terminate)
        env.reset(seed=0)
        infos = waypoint_actions(env, [(12.0, 0.0)], cruise=15.0, stop_when=lambda i: i["collided"])
        info = infos[-1]
        assert info["collided"] and info["min_clearance"] < 0
        assert info["reward_terms"]["obstacles"] == 1.0
        assert info["reward"] == pytest.approx(-1.5 * info["distance_to_goal"] - 30.0)
        assert info["terminated"] == terminate and not info["truncated"]
        env.close()


def rollout(env, seed: int, actions) -> np.ndarray:
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for a in actions:
        out.append(env.step(int(a))[0])
    return np.array(out)


def test_same_seed_gives_identical_trajectories():
    actions = np.random.default_rng(3).integers(0, 4, size=50)
    env = make(scenario="random", disturbance=True)
    first = rollout(env, 11, actions)
    rollout(env, 12, actions[::-1])
    again = rollout(env, 11, actions)
    other = rollout(env, 12, actions)
    np.testing.assert_array_equal(first, again)
    assert not np.array_equal(first, other)
    env.close()


def test_sync_vector_env():
    envs = gym.vector.SyncVectorEnv([lambda: make(scenario="random") for _ in range(3)])
    obs, _ = envs.reset(seed=5)
    assert obs.shape == (3, 4, 9)
    for _ in range(60):  # past one episode: autoreset
        obs, reward, terminated, truncated, info = envs.step(envs.action_space.sample())
    assert obs.shape == (3, 4, 9) and reward.shape == (3,)
    envs.close()


def test_relative_observation():
    env = make(obs_mode="relative", scenario=blocking_scenario())
    obs, _ = env.reset(seed=0)
    features = env.unwrapped.features
    assert obs.shape == (4, len(features)) and obs.shape[1] == 8 + 16
    frame = dict(zip(features, obs[0], strict=True))
    assert frame["goal_distance"] == pytest.approx(12.0)
    assert frame["goal_bearing_sin"] == pytest.approx(0.0, abs=1e-7)
    assert frame["goal_bearing_cos"] == pytest.approx(1.0)
    # the obstacle surface is 3.2 m ahead: beyond the 3 m sonar, so every beam reads 1
    assert all(frame[f"sonar_{k}"] == 1.0 for k in range(16))
    for _ in range(3):
        obs, *_ = env.step(0 if _ % 2 else 1)
    ahead = dict(zip(features, obs[0], strict=True))
    assert min(ahead[f"sonar_{k}"] for k in range(16)) < 1.0
    env.close()


def test_render_returns_rgb_frames():
    env = make(render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (480, 480, 3) and frame.dtype == np.uint8
    env.step(0)
    assert not np.array_equal(env.render(), frame)
    env.close()


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"obs_mode": "pixels"}, "obs_mode = 'pixels'"),
        ({"reward": "fancy"}, "reward = 'fancy'"),
        ({"disturbance": -1.0}, "disturbance = -1.0"),
        ({"control_interval": 0.0}, "control_interval = 0.0"),
        ({"max_steps": 2.5}, "max_steps = 2.5"),
        ({"thrust_range": (5.0, 30.0)}, "thrust_range"),
        ({"history": -1}, "history = -1"),
        ({"n_beams": 0}, "n_beams = 0"),
        ({"scenario": "nowhere"}, "nowhere"),
    ],
)
def test_bad_arguments_are_named(kwargs, match):
    with pytest.raises(ValueError, match=match):
        make(**kwargs)


def test_unsupported_render_mode_is_named():
    with pytest.raises(ValueError, match="render_mode = 'human'"):
        VesselAvoidEnv(render_mode="human")


def test_bad_actions_and_options_are_named():
    env = make()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action = 4"):
        env.step(4)
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(options={"start": (0, 0)})
    env.close()


def test_actuator_settings_beyond_the_fmu_inputs_fail_at_construction():
    with pytest.raises(ValueError, match=r"thrust_range reaches \[-10, 2000\]"):
        VesselAvoidEnv(thrust_range=(-10.0, 2000.0))
    with pytest.raises(ValueError, match="rudder_moment reaches"):
        VesselAvoidEnv(rudder_moment=5000.0)


def test_step_and_reset_after_close_say_the_env_is_closed(vessel_fmu):
    env = VesselAvoidEnv(fmu_path=str(vessel_fmu))
    env.reset(seed=0)
    env.close()
    with pytest.raises(RuntimeError, match="the environment is closed"):
        env.step(0)
    with pytest.raises(RuntimeError, match="the environment is closed"):
        env.reset(seed=0)
    env.close()  # closing twice is fine


@pytest.mark.parametrize(
    ("weights", "message"),
    [
        (5, "reward_weights = 5 must be a mapping"),
        ("x", "must be a mapping"),
        ({"distance": "a"}, "reward weight distance = 'a' must be a number"),
    ],
)
def test_reward_weights_of_the_wrong_type_are_named(vessel_fmu, weights, message):
    with pytest.raises(ValueError, match=message):
        VesselAvoidEnv(fmu_path=str(vessel_fmu), reward_weights=weights)
