"""The closed-loop servo run (3.4.4) in the spatula scene: a model that reads the step before gets it."""

from __future__ import annotations

import numpy as np
import torch

from contactkit.datasets.contact_dynamics import ContactDynamicsDataConfig
from contactkit.models.contact_dynamics import ContactDynamicsConfig, ContactDynamicsModel
from contactkit.sim.spatula import SpatulaScene
from contactkit.train.servo_eval import ServoConfig, goal_rng, run_servo, scripted_goals


def test_closed_loop_hands_a_prev_step_model_the_last_wrench_and_action():
    torch.manual_seed(0)
    model = ContactDynamicsModel(ContactDynamicsConfig(
        prev_step=True, n_points=64, latent=16, wrench_embed=8, action_embed=8, pointnet_widths=(8,),
        pointnet_head=(), wrench_hidden=(8,), dynamics_hidden=(16,), offset_hidden=(8,), contact_hidden=(8,),
        line_hidden=(8,), wrench_head_hidden=(8,)))
    seen = []  # what the wrench MLP read at each encode: [history (4 x 6), prev_wrench, prev_action], normalised
    model.wrench_mlp.register_forward_hook(lambda mod, args, out: seen.append(args[0][0].detach().clone()))
    cfg = ServoConfig(goal_steps=4, max_steps=4, n_samples=16)
    scene = SpatulaScene("spatula_a", seed=0)
    X_begin, goals = scripted_goals(scene, "straight", goal_rng(0, 0, "straight", "spatula_a"), cfg)
    res = run_servo(model, SpatulaScene("spatula_a", seed=0), X_begin, goals, cfg,
                    ContactDynamicsDataConfig(n_points=64), seed=0)
    assert res["steps"] >= 2
    # MPPI encodes once per plan and once more for its final rollout (no new wrench MLP call there)
    encodes = [x for x in seen if x.shape[0] == 4 * 6 + 12]
    assert len(encodes) >= 2
    first, second = encodes[0], encodes[1]
    # at the start the robot held still: the step's own newest wrench, no motion
    torch.testing.assert_close(first[24:30], first[18:24])
    torch.testing.assert_close(first[30:], model.normalize("action", torch.zeros(6)))
    # the next step reads the previous call's newest wrench and a non-zero commanded action
    torch.testing.assert_close(second[24:30], first[18:24])
    assert not torch.allclose(second[30:], model.normalize("action", torch.zeros(6)))
    assert np.isfinite(res["iou"])
