"""The first things a new user tries: their own env in every form Gymnasium and
stable-baselines3 users pass it, `--resume` on a job script's command, `hapg --version`, and a
damaged run folder."""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from envs_for_tests import REGISTERED_ID
from test_cli import QUICK, assert_one_line_error, hapg_cli

import hapg
from hapg.checkpoint import CHECKPOINT_NAME, PREVIOUS_CHECKPOINT_NAME, load_checkpoint

TESTS = Path(__file__).parent
MODULE_ID = f"envs_for_tests:{REGISTERED_ID}"


def make_pendulum() -> gym.Env:
    """A module-level factory: picklable, so worker processes can build their own env."""
    return gym.make("Pendulum-v1")


def with_tests_on_path() -> dict[str, str]:
    """The environment of a CLI run that can import envs_for_tests (the user's own module)."""
    path = os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")])
    return {**os.environ, "PYTHONPATH": path}


# -- the env, in every form ----------------------------------------------------------------


def test_module_id_form_trains_from_the_api():
    model = hapg.REINFORCE(MODULE_ID, verbose=0, workers=0, batch_size=50).learn(100)
    assert model.config.env == MODULE_ID
    assert model.config.horizon == 12  # the registered time limit, found after the import


def test_module_id_form_in_train_evaluate_and_compare(tmp_path):
    import subprocess

    def cli(*args):
        return subprocess.run(
            [str(Path(os.sys.executable).parent / "hapg"), *map(str, args)],
            capture_output=True, text=True, cwd=tmp_path, env=with_tests_on_path(), timeout=300,
        )  # fmt: skip

    trained = cli("train", "--env", MODULE_ID, "--algo", "reinforce", "--total-steps", "200",
                  "--set", "batch_size=100", "--no-progress", "--workers", "2", "--out", "run")  # fmt: skip
    assert trained.returncode == 0, trained.stderr
    evaluated = cli("evaluate", "run", "--episodes", "2")
    assert evaluated.returncode == 0, evaluated.stderr
    compared = cli("compare", "--envs", MODULE_ID, "--algos", "reinforce", "--seeds", "1",
                   "--total-steps", "200", "--set", "batch_size=100", "--out", "study")  # fmt: skip
    assert compared.returncode == 0, compared.stderr
    missing = cli("train", "--env", "no_such_module:X-v0", "--no-progress")
    assert missing.returncode == 1 and "cannot import 'no_such_module'" in missing.stderr
    # With a horizon given, the time limit is not looked up first: the env's making says it.
    missing = cli("train", "--env", "no_such_module:X-v0", "--set", "horizon=10", "--no-progress")
    assert missing.returncode == 1 and "Traceback" not in missing.stderr, missing.stderr
    assert "no_such_module" in missing.stderr


@pytest.mark.parametrize(
    "script, advice",
    [
        (
            "import hapg\n"
            "hapg.REINFORCE('Pendulum-v1', verbose=0, workers=2, batch_size=50).learn(100)\n",
            "or pass workers=0",
        ),
        (
            "from hapg.compare import plan_study, run_study\n"
            "study = plan_study(['Pendulum-v1'], ['reinforce'], [0, 1], 'study',\n"
            "                   total_steps=100, settings={'batch_size': 50})\n"
            "run_study(study, jobs=2)\n",
            "or run the study with jobs=1",
        ),
    ],
    ids=["sampler", "study"],
)
def test_a_script_that_trains_without_a_main_guard_is_told_so(tmp_path, script, advice):
    """Worker processes import the main script again; one that trains at its top level used
    to end in multiprocessing's traceback from each worker and a bare "exited unexpectedly"
    (a study's jobs all failed as if they had crashed)."""
    import subprocess

    path = tmp_path / "train.py"
    path.write_text(script)
    ran = subprocess.run([os.sys.executable, str(path)], capture_output=True, text=True,
                         cwd=tmp_path, timeout=300)  # fmt: skip
    assert ran.returncode == 1
    last = ran.stderr.strip().splitlines()[-1]
    assert f"imported {path}, which starts training when it is imported" in last, ran.stderr
    assert 'if __name__ == "__main__":' in last and advice in last
    assert "bootstrapping phase" not in ran.stderr  # multiprocessing's own message is not shown


def test_an_env_without_a_time_limit_asks_for_a_horizon():
    from hapg.sampling import EnvError

    no_limit = "hapg_tests/NoTimeLimit-v0"
    if no_limit not in gym.registry:
        gym.register(no_limit, entry_point="gymnasium.envs.classic_control:PendulumEnv")
    with pytest.raises(EnvError, match=r"horizon: 'hapg_tests/NoTimeLimit-v0' has no time limit"):
        hapg.REINFORCE(no_limit, verbose=0)
    assert hapg.REINFORCE(no_limit, verbose=0, horizon=20).config.horizon == 20


def test_a_factory_with_workers_and_an_instance_without():
    from_factory = hapg.REINFORCE(make_pendulum, verbose=0, workers=2, batch_size=400).learn(800)
    assert from_factory.config.env == "Pendulum-v1"
    assert from_factory.config.horizon == 200  # the env's own time limit
    instance = hapg.REINFORCE(gym.make("Pendulum-v1"), verbose=0, workers=0, batch_size=400)
    instance.learn(800)
    mean, _ = instance.evaluate(episodes=2)
    assert np.isfinite(mean)
    # The same seed gives the same run whichever form named the env.
    by_id = hapg.REINFORCE("Pendulum-v1", verbose=0, workers=0, batch_size=400).learn(800)
    np.testing.assert_array_equal(by_id.policy.get_params(), instance.policy.get_params())


def test_an_env_in_a_form_that_cannot_work_is_named():
    with pytest.raises(ValueError, match=r"an env instance can only be sampled in this process"):
        hapg.REINFORCE(gym.make("Pendulum-v1"), verbose=0, workers=2)
    with pytest.raises(ValueError, match=r"cannot be sent to the worker processes"):
        hapg.REINFORCE(lambda: gym.make("Pendulum-v1"), verbose=0, workers=2)
    with pytest.raises(ValueError, match=r"expected a Gymnasium env id \(str\), a factory"):
        hapg.REINFORCE(42, verbose=0)


def test_a_run_from_a_factory_loads_with_it(tmp_path):
    hapg.REINFORCE(make_pendulum, verbose=0, workers=0, batch_size=400, run_dir=tmp_path).learn(400)
    again = hapg.load(tmp_path, env=make_pendulum)
    again.verbose = 0
    again.learn(800)
    assert again.num_timesteps >= 800


# -- the command line ----------------------------------------------------------------------


def test_version_and_the_methods_in_train_help():
    version = hapg_cli("--version")
    assert version.returncode == 0 and version.stdout.strip() == f"hapg {hapg.__version__}"
    helped = hapg_cli("train", "--help")
    for name, method in hapg.methods.METHODS.items():
        assert f"  {name:10s} {method.summary}" in helped.stdout


def test_resume_accepts_the_runs_own_flags_and_names_a_different_one(tmp_path):
    command = ["train", "--env", "CartPole", "--algo", "hapg", "--seed", "3", *QUICK,
               "--out", tmp_path / "run"]  # fmt: skip
    first = hapg_cli(*command, "--total-steps", "1000")
    assert first.returncode == 0, first.stderr
    # The job script's command, with --resume added, goes on.
    again = hapg_cli(*command, "--total-steps", "2000", "--resume", tmp_path / "run")
    assert again.returncode == 0, again.stderr
    differs = hapg_cli(*command[:-2], "--seed", "4", "--resume", tmp_path / "run")
    assert_one_line_error(differs, "--seed is 3 for this run, not 4")
    other_set = hapg_cli("train", "--resume", tmp_path / "run", "--set", "m=200")
    assert_one_line_error(other_set, "--set m is 100 for this run, not 200")
    preset = hapg_cli("train", "--resume", tmp_path / "run", "--preset", "paper")
    assert_one_line_error(preset, "--preset paper: ")


# -- a damaged run folder ------------------------------------------------------------------


def _run_with_two_checkpoints(run_dir: Path) -> None:
    hapg.HAPG("CartPole", verbose=0, workers=0, m0=500, m=100, checkpoint_every=1,
              checkpoint_min_seconds=0.0,
              run_dir=run_dir).learn(900)  # fmt: skip
    assert (run_dir / PREVIOUS_CHECKPOINT_NAME).exists()


def test_the_checkpoint_before_the_latest_is_kept(tmp_path):
    _run_with_two_checkpoints(tmp_path)
    _, latest = load_checkpoint(tmp_path / CHECKPOINT_NAME)
    _, previous = load_checkpoint(tmp_path / PREVIOUS_CHECKPOINT_NAME)
    assert previous["iteration"] < latest["iteration"]


@pytest.mark.parametrize("damage", ["truncated", "garbage"])
def test_a_damaged_checkpoint_is_one_line_naming_it_and_the_one_before(tmp_path, damage):
    _run_with_two_checkpoints(tmp_path / "run")
    path = tmp_path / "run" / CHECKPOINT_NAME
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2] if damage == "truncated" else b"not a zip file")
    with pytest.raises(ValueError, match=r"checkpoint\.npz: damaged or not a hapg checkpoint"):
        hapg.load(tmp_path / "run")
    for args in (["train", "--resume", "run"], ["evaluate", "run"]):
        result = hapg_cli(*args, cwd=tmp_path)
        assert_one_line_error(result, "damaged or not a hapg checkpoint", PREVIOUS_CHECKPOINT_NAME)
    # The one before goes on, and progress.csv is cut back to it.
    _, before = load_checkpoint(tmp_path / "run" / PREVIOUS_CHECKPOINT_NAME)
    resumed = hapg_cli("train", "--resume", f"run/{PREVIOUS_CHECKPOINT_NAME}", "--no-progress",
                       "--total-steps", "1500", cwd=tmp_path)  # fmt: skip
    assert resumed.returncode == 0, resumed.stderr
    _, meta = load_checkpoint(tmp_path / "run")
    assert meta["num_timesteps"] >= 1500
    with (tmp_path / "run" / "progress.csv").open() as f:
        iterations = [int(r["time/iterations"]) for r in csv.DictReader(f)]
    # One row per iteration, in order: the rows past the one before were cut, then rewritten.
    assert iterations == list(range(1, meta["iteration"] + 1))
    assert before["iteration"] < meta["iteration"]


def test_a_damaged_config_json_is_one_line_naming_it(tmp_path):
    _run_with_two_checkpoints(tmp_path / "run")
    (tmp_path / "run" / "config.json").write_text('{"config": {"env": ')
    with pytest.raises(ValueError, match=r"config\.json: not a readable run record"):
        hapg.load(tmp_path / "run")
    result = hapg_cli("train", "--resume", "run", cwd=tmp_path)
    assert_one_line_error(result, "config.json: not a readable run record")
    study = hapg_cli("compare", "--envs", "CartPole", "--algos", "hapg", "--seeds", "1",
                     "--out", "study", "--set", "m0=500", cwd=tmp_path)  # fmt: skip
    assert study.returncode == 0, study.stderr
    (tmp_path / "study" / "CartPole-hapg-seed0" / "config.json").write_text("{")
    again = hapg_cli("compare", "--envs", "CartPole", "--algos", "hapg", "--seeds", "1",
                     "--out", "study", "--set", "m0=500", cwd=tmp_path)  # fmt: skip
    assert_one_line_error(again, "config.json")


def test_compare_names_a_damaged_checkpoint(tmp_path):
    plan = ["compare", "--envs", "CartPole", "--algos", "hapg", "--seeds", "1", "--out", "study",
            "--total-steps", "1500", "--set", "m0=500", "--set", "m=100"]  # fmt: skip
    first = hapg_cli(*plan[:-6], "--total-steps", "700", *plan[-4:], cwd=tmp_path)
    assert first.returncode == 0, first.stderr
    (tmp_path / "study" / "CartPole-hapg-seed0" / CHECKPOINT_NAME).write_bytes(b"PK\x03\x04")
    again = hapg_cli(*plan, cwd=tmp_path)
    assert again.returncode == 1
    assert "checkpoint.npz: damaged or not a hapg checkpoint" in again.stderr
    assert json.loads((tmp_path / "study" / "study.json").read_text())


class _CloseCounting(gym.Wrapper):
    closed = 0

    def close(self) -> None:
        type(self).closed += 1
        super().close()


def test_hapg_never_closes_the_callers_env_instance():
    env = _CloseCounting(gym.make("Pendulum-v1"))
    model = hapg.REINFORCE(env, verbose=0, workers=0, batch_size=400).learn(800)
    model.evaluate(episodes=1)
    assert _CloseCounting.closed == 0


def test_a_run_made_from_a_factory_is_not_resumed_on_its_plain_id(tmp_path):
    hapg.REINFORCE(make_pendulum, verbose=0, workers=0, batch_size=400, run_dir=tmp_path).learn(400)
    with pytest.raises(ValueError, match=r"made from a factory, not from its id 'Pendulum-v1'"):
        hapg.load(tmp_path)


def test_sb3_names_and_bad_numbers():
    model = hapg.REINFORCE("CartPole", verbose=0, workers=0, batch_size=400)
    model.learn(total_timesteps=800)  # stable-baselines3's name for the budget
    assert model.num_timesteps >= 800
    assert hapg.HAPG("CartPole", verbose=0, m0=1e3).config.m0 == 1000  # an integral float
    with pytest.raises(ValueError, match=r"epoch_length: expected an integer, got 2.5"):
        hapg.HAPG("CartPole", epoch_length=2.5)
    with pytest.raises(ValueError, match=r"seed: expected a non-negative integer"):
        hapg.HAPG("CartPole", seed=-1)
    with pytest.raises(TypeError, match=r"not a method: use a named one"):
        hapg.VarianceReduced("CartPole")


def test_train_names_its_folder_as_compare_does(tmp_path):
    result = hapg_cli("train", "--algo", "ismbpg", "--preset", "paper", "--total-steps", "4000",
                      "--no-progress", "--workers", "0", cwd=tmp_path)  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "runs" / "CartPole-ismbpg-clip0_1.2-seed0" / CHECKPOINT_NAME).exists()


def test_a_folder_left_by_a_run_that_never_checkpointed_is_refused(tmp_path):
    (tmp_path / "runs" / "CartPole-hapg-seed0").mkdir(parents=True)
    (tmp_path / "runs" / "CartPole-hapg-seed0" / "config.json").write_text('{"config": {}}')
    result = hapg_cli("train", *QUICK, cwd=tmp_path)
    assert_one_line_error(result, "stopped before its first checkpoint")


# -- acting with a trained model, as stable-baselines3's predict ---------------------------


def test_predict_acts_as_the_env_receives_it_and_as_evaluate_does():
    # SB3's loop: obs, _ = env.reset(); action, _ = model.predict(obs, deterministic=True).
    model = hapg.REINFORCE("Pendulum-v1", verbose=0, workers=0, init_std=3.0, seed=4)
    env = gym.make("Pendulum-v1")
    obs, _ = env.reset(seed=0)
    action, state = model.predict(obs, deterministic=True)
    assert state is None and action.shape == (1,) and action.dtype == np.float64
    mean = model.policy.mode(obs.astype(np.float64))  # the policy's own calls take float64
    np.testing.assert_array_equal(action, np.clip(mean, -2.0, 2.0))
    # A batch of observations gives a batch of actions; every sample lies in the bounds the
    # env accepts (σ = 3 against bounds of ±2: most samples would fall outside unclipped).
    batch = np.stack([env.observation_space.sample() for _ in range(200)])
    sampled, _ = model.predict(batch)
    assert sampled.shape == (200, 1)
    assert np.all(np.abs(sampled) <= 2.0) and np.mean(np.abs(sampled) == 2.0) > 0.3
    # Samples come from the model's own stream, seeded by the run seed: a second model with
    # the same seed predicts the same, and predicting moves none of the training's streams.
    twin = hapg.REINFORCE("Pendulum-v1", verbose=0, workers=0, init_std=3.0, seed=4)
    np.testing.assert_array_equal(twin.predict(batch)[0], sampled)
    trained, untouched = (
        hapg.REINFORCE("Pendulum-v1", verbose=0, workers=0, batch_size=400, seed=1) for _ in "ab"
    )
    trained.predict(batch)
    trained.learn(800)
    untouched.learn(800)
    assert trained.policy.get_params().tobytes() == untouched.policy.get_params().tobytes()
    # The same loop as evaluate's gives evaluate's return.
    total, done = 0.0, False
    obs, _ = env.reset(seed=7)
    while not done:
        action, _ = model.predict(obs, deterministic=True)
        obs, reward, terminated, truncated, _ = env.step(action)
        total += float(reward)
        done = terminated or truncated
    assert model.evaluate(episodes=1, seed=7) == (total, 0.0)
    env.close()


def test_predict_on_a_discrete_env_and_bad_observations():
    model = hapg.REINFORCE("CartPole-v1", verbose=0, workers=0)
    obs, _ = gym.make("CartPole-v1").reset(seed=0)
    action, _ = model.predict(obs, deterministic=True)
    assert action.shape == () and action.dtype == np.int64
    assert int(action) == model.policy.mode(obs.astype(np.float64))
    assert model.predict(np.stack([obs, obs]))[0].shape == (2,)
    with pytest.raises(ValueError, match=r"observation: expected shape \(4,\) or \(n, 4\)"):
        model.predict(np.zeros(3))
    with pytest.raises(ValueError, match=r"observation: .*not finite"):
        model.predict(np.array([0.0, np.nan, 0.0, 0.0]))
