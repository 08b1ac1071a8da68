"""Videos of a greedy episode: MP4 and GIF, from a JAX-native MinAtar run (grid drawn) and
from a host-loop env's rgb_array rendering."""

import gymnasium as gym
import imageio.v2 as imageio
import jax
import numpy as np
import pytest

import qlearn
from qlearn.cli import main
from qlearn.loops import host, recording

pytestmark = pytest.mark.edge


# Reading the MP4 back (imageio.mimread) starts ffmpeg from this JAX process with a
# pre-exec step, and Python then warns about fork; qlearn's own writer silences it.
@pytest.mark.filterwarnings("ignore:os.fork:RuntimeWarning")
def test_evaluate_video_of_a_minatar_run(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["train", "--env", "Breakout-MinAtar", "--network", "minatar_cnn",
                 "--total-steps", "64", "--num-envs", "4", "--train-period", "4",
                 "--learning-starts", "32", "--eval-period", "64", "--num-eval-episodes", "1",
                 "--num-heldout-states", "8", "--buffer-size", "128", "--out", str(out),
                 "--no-progress"]) == 0
    assert main(["evaluate", str(out), "--episodes", "1", "--video"]) == 0
    assert "video of one episode" in capsys.readouterr().out
    frames = imageio.mimread(out / "video.mp4")
    assert len(frames) >= 2 and frames[0].shape == (240, 240, 3)
    gif = tmp_path / "episode.gif"
    path, total, num_frames = qlearn.api.record_video(out, gif)
    assert path == gif and len(imageio.mimread(gif)) == num_frames >= 2
    assert main(["evaluate", str(out), "--video", str(tmp_path / "x.avi")]) == 2


def test_grid_drawing_colours_each_channel():
    obs = np.zeros((10, 10, 2))
    obs[0, 0, 0] = 1
    obs[9, 9, 1] = 1
    image = recording.grid_to_rgb(obs)
    cell = recording.CELL_PIXELS
    assert image.shape == (10 * cell, 10 * cell, 3)
    assert image[0, 0].any() and image[-1, -1].any() and not image[cell * 5, cell * 5].any()
    assert not np.array_equal(image[0, 0], image[-1, -1])


class PaintEnv(gym.Env):
    """Renders its step count as the image's brightness; ends after 5 steps."""

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, render_mode=None):
        self.observation_space = gym.spaces.Box(0.0, 10.0, (1,), np.float32)
        self.action_space = gym.spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.array([0.0], np.float32), {}

    def step(self, action):
        self.t += 1
        return np.array([self.t], np.float32), 1.0, self.t >= 5, False, {}

    def render(self):
        return np.full((16, 16, 3), 40 * self.t, np.uint8)


def test_host_episode_frames_come_from_the_env_renderer():
    agent = qlearn.DQNConfig(buffer_size=64, batch_size=4, learning_starts=10**6)
    train = qlearn.TrainConfig(env="Paint", loop="host", num_envs=1, total_steps=16,
                               eval_period=16, num_eval_episodes=1, num_heldout_states=2)
    trainer = host.make_trainer(agent, train, env=PaintEnv)
    params = trainer.agent.init(jax.random.PRNGKey(0), np.zeros(1, np.float32),
                                qlearn.agents.dqn.hyperparams(agent)).params
    frames, total = recording.host_episode(trainer, params, seed=0)
    assert total == 5.0 and [int(f[0, 0, 0]) for f in frames] == [0, 40, 80, 120, 160, 200]
