"""Our NoiseSchedule against diffusers' DDPM/DDIM schedulers."""
import pytest
import torch

from cdp.modules import NoiseSchedule

import diffusers  # a dev dependency: the reference we must match


@pytest.mark.parametrize("prediction_type", ["sample", "epsilon"])
@pytest.mark.parametrize("steps", [10, 16])
def test_ddim_matches_diffusers(prediction_type, steps):
    ours = NoiseSchedule(100, steps, prediction_type, clip_sample=True)
    ref = diffusers.DDIMScheduler(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2", clip_sample=True,
                                  set_alpha_to_one=True, steps_offset=0, prediction_type=prediction_type)
    ref.set_timesteps(steps)
    assert ours.timesteps.tolist() == ref.timesteps.tolist()
    g = torch.Generator().manual_seed(0)
    x_ours = x_ref = torch.randn(3, 12, 4, generator=g)
    for i, t in enumerate(ref.timesteps):
        out = torch.randn(3, 12, 4, generator=g) * 1.5  # a model output, deliberately out of [-1, 1]
        x_ref = ref.step(out, t, x_ref).prev_sample
        x_ours = ours.step(out, i, x_ours)
        torch.testing.assert_close(x_ours, x_ref, atol=1e-5, rtol=1e-5)


def test_add_noise_matches_ddpm():
    ours = NoiseSchedule(100, 10)
    ref = diffusers.DDPMScheduler(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2")
    torch.testing.assert_close(ours.alphas_cumprod, ref.alphas_cumprod, atol=1e-7, rtol=1e-6)
    x0, eps = torch.randn(5, 12, 4), torch.randn(5, 12, 4)
    t = torch.tensor([0, 10, 50, 98, 99])
    torch.testing.assert_close(ours.add_noise(x0, eps, t), ref.add_noise(x0, eps, t), atol=1e-6, rtol=1e-6)
