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
    # Evaluating needs only the checkpoint, which holds the settings.
    evaluated = hapg_cli("evaluate", "run", "--episodes", "1", cwd=tmp_path)
    assert evaluated.returncode == 0, evaluated.stderr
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


# -- what a new user gets wrong (from a review of the user paths) ----------------------------


def _saved_model(path: Path) -> None:
    model = hapg.HAPG("CartPole", verbose=0, workers=0, m0=500, m=100)
    model.learn(700)
    model.save(path)


def test_a_saved_file_resumes_into_the_out_folder_and_nowhere_else(tmp_path):
    _saved_model(tmp_path / "saved.npz")
    result = hapg_cli("train", "--resume", "saved.npz", *QUICK[:1], cwd=tmp_path)
    assert_one_line_error(result, "--resume saved.npz", "not in a run folder", "--out")
    result = hapg_cli("train", "--resume", "saved.npz", "--out", "goes-on", "--total-steps",
                      "1500", "--no-progress", cwd=tmp_path)  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "rows it lacks are lost" not in result.stdout + result.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["goes-on", "saved.npz"]
    _, meta = load_checkpoint(tmp_path / "goes-on")
    assert meta["num_timesteps"] >= 1500
    _, saved = load_checkpoint(tmp_path / "saved.npz")
    with (tmp_path / "goes-on" / "progress.csv").open() as f:  # from where it was saved
        assert len(list(csv.DictReader(f))) == meta["iteration"] - saved["iteration"]
    # Another run's folder is not written into; a file is not a folder; a missing file is said.
    result = hapg_cli("train", "--resume", "saved.npz", "--out", "goes-on", cwd=tmp_path)
    assert_one_line_error(result, "--out goes-on", "holds a run already", "--resume goes-on")
    (tmp_path / "a-file").write_text("")
    result = hapg_cli("train", "--resume", "saved.npz", "--out", "a-file", cwd=tmp_path)
    assert_one_line_error(result, "--out a-file: a file, not a folder")
    result = hapg_cli("train", "--resume", "no-such.npz", "--out", "x", cwd=tmp_path)
    assert_one_line_error(result, "--resume no-such.npz: no such file or run folder")
    # A finished run says that there is nothing left to train.
    result = hapg_cli("train", "--resume", "goes-on", "--total-steps", "1500", "--no-progress",
                      cwd=tmp_path)  # fmt: skip
    assert result.returncode == 0 and "nothing to train" in result.stdout, result.stderr


def test_a_run_folders_previous_checkpoint_resumes_there_without_its_config_json(tmp_path):
    _run_with_two_checkpoints(tmp_path / "run")
    (tmp_path / "run" / "config.json").unlink()  # the record lost; the checkpoints are there
    result = hapg_cli("train", "--resume", f"run/{PREVIOUS_CHECKPOINT_NAME}", "--no-progress",
                      "--total-steps", "1200", cwd=tmp_path)  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert load_checkpoint(tmp_path / "run")[1]["num_timesteps"] >= 1200


def _rewritten(src: Path, dst: Path, drop: str = "", **header: object) -> None:
    with np.load(src) as data:
        arrays = {k: data[k] for k in data.files if k != drop}
    meta = json.loads(arrays["__meta__"].tobytes().decode())
    meta.update(header)
    meta = {k: v for k, v in meta.items() if v is not None}
    arrays["__meta__"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    np.savez(dst, **arrays)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "drop, header, needle",
    [
        ("theta", {}, "no entry 'theta'"),
        ("algo/spread_weighted_sum", {}, "the hapg state it holds lacks 'weighted_sum'"),
        ("", {"iteration": None}, "header has no 'iteration'"),
        ("", {"sampler_calls": "zzz"}, "header's 'sampler_calls' is 'zzz'"),
        ("", {"num_timesteps": "zzz"}, "header's 'num_timesteps' is 'zzz'"),
        ("", {"config": "zzz"}, "header's 'config' is 'zzz'"),
    ],
)
def test_a_checkpoint_that_lacks_an_entry_is_one_line_naming_it(tmp_path, drop, header, needle):
    _saved_model(tmp_path / "saved.npz")
    with np.load(tmp_path / "saved.npz") as data:
        assert drop == "" or drop in data.files  # the damage is to a real entry
    _rewritten(tmp_path / "saved.npz", tmp_path / "damaged.npz", drop, **header)
    with pytest.raises(ValueError, match="damaged or not a hapg checkpoint"):
        hapg.load(tmp_path / "damaged.npz")
    assert_one_line_error(hapg_cli("evaluate", "damaged.npz", cwd=tmp_path), needle)


def test_a_file_that_is_not_a_zip_is_not_called_pickled_data(tmp_path):
    (tmp_path / "text.npz").write_text("hello\n")
    result = hapg_cli("evaluate", "text.npz", cwd=tmp_path)
    assert_one_line_error(result, "damaged or not a hapg checkpoint", "not a complete .npz")
    assert "pickle" not in result.stderr


class NoLimitEnv(gym.Env):
    """An env with no spec and no TimeLimit: nothing says how long an episode may be."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float64)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(2), {}

    def step(self, action):
        return np.zeros(2), 0.0, False, False, {}


def test_an_env_instance_without_a_time_limit_asks_for_a_horizon():
    with pytest.raises(ValueError, match="horizon: the env 'NoLimitEnv' has no time limit"):
        hapg.REINFORCE(NoLimitEnv(), verbose=0, workers=0)
    model = hapg.REINFORCE(NoLimitEnv(), verbose=0, workers=0, horizon=5, batch_size=10)
    assert model.learn(10).config.horizon == 5
    # A TimeLimit put on by hand has no spec; its limit is the horizon all the same.
    limited = gym.wrappers.TimeLimit(NoLimitEnv(), max_episode_steps=7)
    model = hapg.REINFORCE(limited, verbose=0, workers=0, batch_size=10)
    assert model.config.horizon == 7 and model.config.env == "NoLimitEnv"


def test_a_module_id_is_imported_from_the_current_folder(tmp_path):
    source = (TESTS / "envs_for_tests.py").read_text().replace("envs_for_tests:", "my_envs:")
    (tmp_path / "my_envs.py").write_text(source)
    env_id = f"my_envs:{REGISTERED_ID}"
    result = hapg_cli("train", "--env", env_id, "--algo", "reinforce", "--total-steps", "40",
                      "--set", "batch_size=20", *QUICK[:3], "--out", "run", cwd=tmp_path)  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert hapg_cli("evaluate", "run", "--episodes", "1", cwd=tmp_path).returncode == 0


@pytest.mark.parametrize(
    "settings, error, needle",
    [
        ({"lr": "0.1"}, ValueError, "lr: expected a real number, got '0.1'"),
        ({"gamma": "0.9"}, ValueError, "gamma: expected a real number"),
        ({"hidden_sizes": 8}, ValueError, "hidden_sizes: expected a sequence of numbers"),
        ({"hidden_sizes": (8.5,)}, ValueError, "hidden_sizes: expected whole numbers"),
        ({"center_adv": "no"}, ValueError, "center_adv: expected True or False"),
        ({"m": "100"}, ValueError, "m: expected an integer"),
        ({"lr": np.complex128(0.1 + 1j)}, ValueError, "lr: expected a real number"),
        ({"lr": 10**400}, ValueError, "lr: .* is too large for a float"),
    ],
)
def test_a_setting_of_the_wrong_kind_is_named(settings, error, needle):
    with pytest.raises(error, match=needle):
        hapg.HAPG("CartPole", verbose=0, workers=0, **settings)


def test_numpy_numbers_and_lists_are_settings_of_their_kind():
    model = hapg.ISMBPG("CartPole", verbose=0, workers=0, m=np.int64(100),
                        mbpg_k=np.float32(0.5), hidden_sizes=np.array([8, 4]),
                        weight_clip=[0, 2])  # fmt: skip
    config = model.config
    assert (config.m, config.mbpg_k, config.hidden_sizes, config.weight_clip) == (
        100, 0.5, (8, 4), (0.0, 2.0)
    )  # fmt: skip
    assert type(config.m) is int and type(config.mbpg_k) is float
    with pytest.raises(ValueError, match="weight_clip: expected a sequence of numbers"):
        hapg.ISMBPG("CartPole", verbose=0, workers=0, weight_clip=5)
    with pytest.raises(ValueError, match="env: expected a string"):
        hapg.HAPG.from_config(hapg.RunConfig(env=1, algo="hapg"))  # type: ignore[arg-type]


def test_learn_evaluate_and_paths_name_a_bad_argument(tmp_path):
    model = hapg.REINFORCE("CartPole", verbose=0, workers=0, batch_size=100)
    for bad, error in (("10000", TypeError), (True, TypeError), ([600], TypeError),
                       (2.5, ValueError), (float("nan"), ValueError)):  # fmt: skip
        with pytest.raises(error, match="total_steps: expected"):
            model.learn(bad)
    with pytest.raises(TypeError, match="callback: expected a function"):
        model.learn(200, callback=5)  # type: ignore[arg-type]
    assert model.num_timesteps == 0  # refused before any iteration ran
    assert model.learn(2e2).num_timesteps >= 200  # a whole float is a budget
    with pytest.raises(ValueError, match="episodes: expected a whole number"):
        model.evaluate(episodes=2.5)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="run_dir: expected a path"):
        hapg.REINFORCE("CartPole", verbose=0, run_dir=123)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="path: expected a path"):
        model.save(123)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="is a folder"):
        model.save(tmp_path)
    with pytest.raises(TypeError, match="path: expected a path"):
        hapg.load(123)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="threads: expected a count from 1"):
        hapg.set_num_threads(-1)
    with pytest.raises(ValueError, match=r"threads: expected a count from 1 to \d+, got 10{40}$"):
        hapg.set_num_threads(10**40)
    with pytest.raises(TypeError, match=r"threads: expected a whole number, got 2\.0"):
        hapg.set_num_threads(2.0)  # type: ignore[arg-type]


def test_cli_flags_that_would_be_clamped_or_overridden_are_refused(tmp_path):
    for args, needle in (
        (["--set", "lr=0.1", "--set", "lr=0.2"], "--set lr: given twice"),
        (
            ["--set", "total_steps=7000", "--total-steps", "1000"],
            "--set total_steps: given with --total-steps too",
        ),
        (["--set", "workers=1", "--workers", "0"], "--set workers: given with --workers too"),
        (["--set", "=3"], "with a setting's name as KEY"),
    ):
        assert_one_line_error(hapg_cli("train", *args, cwd=tmp_path), needle)
    clash = hapg_cli("compare", "--envs", "CartPole", "--out", "s", "--total-steps", "10",
                     "--set", "total_steps=20", cwd=tmp_path)  # fmt: skip
    assert_one_line_error(clash, "--set total_steps: given with --total-steps too")
    result = hapg_cli("train", "--log-interval", "0", cwd=tmp_path)
    assert result.returncode == 2 and "--log-interval: expected 1 or more" in result.stderr
    result = hapg_cli("train", "extra", cwd=tmp_path)
    assert result.returncode == 2 and "usage: hapg train" in result.stderr
    assert "unrecognized arguments: extra" in result.stderr
    result = hapg_cli("--bogus", "train", cwd=tmp_path)
    assert result.returncode == 2 and "usage: hapg [-h]" in result.stderr
    assert "unrecognized arguments: --bogus" in result.stderr
    (tmp_path / "a-file").write_text("")
    assert_one_line_error(
        hapg_cli("train", "--out", "a-file", cwd=tmp_path), "a file, not a folder"
    )
    assert not any(p.is_dir() for p in tmp_path.iterdir())  # nothing trained


def test_a_run_records_the_commit_its_code_was_built_from():
    import re
    import subprocess

    from hapg import _core
    from hapg.metadata import run_metadata

    def git(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(["git", *args], cwd=TESTS.parent, capture_output=True, text=True)

    top = git("rev-parse", "--show-toplevel")
    if top.returncode != 0 or Path(top.stdout.strip()).resolve() != TESTS.parent.resolve():
        pytest.skip("the tests do not sit in a git checkout of hapg")
    built = _core.__git_commit__
    assert re.fullmatch(r"[0-9a-f]{40}|[0-9a-f]{64}", built), built  # built from this checkout
    # A commit of this repository, and HEAD's or one before it (not another repository's).
    assert git("merge-base", "--is-ancestor", built, "HEAD").returncode == 0, built
    # Run from the checkout itself (an editable install): its HEAD; installed with pip: the
    # commit the extension was built from.
    editable = Path(hapg.__file__).parent.parent.resolve() == TESTS.parent.resolve()
    head = git("rev-parse", "HEAD").stdout.strip()
    assert run_metadata()["git_commit"] == (head if editable else built)
