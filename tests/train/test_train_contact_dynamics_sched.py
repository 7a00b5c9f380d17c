"""The contact_dynamics family's optional cosine learning-rate schedule."""

import pytest
import torch

from contactkit.errors import ContactkitError
from contactkit.models.contact_dynamics import ContactDynamicsConfig
from contactkit.train.contact_dynamics import ContactDynamicsModule


class _Trainer:
    max_epochs = 10


def test_cosine_schedule_decays_lr_to_one_percent():
    module = ContactDynamicsModule(ContactDynamicsConfig(), None, lr=1e-3, schedule="cosine")
    module.trainer = _Trainer()  # configure_optimizers reads max_epochs only
    conf = module.configure_optimizers()
    opt, sched = conf["optimizer"], conf["lr_scheduler"]["scheduler"]
    lrs = []
    for _ in range(10):
        lrs.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    assert lrs[0] == pytest.approx(1e-3)
    assert all(b < a for a, b in zip(lrs, lrs[1:]))
    assert opt.param_groups[0]["lr"] == pytest.approx(1e-5)


def test_no_schedule_is_a_plain_adam_and_unknown_schedule_is_refused():
    module = ContactDynamicsModule(ContactDynamicsConfig(), None, schedule="none")
    assert isinstance(module.configure_optimizers(), torch.optim.Adam)
    with pytest.raises(ContactkitError, match="optim.schedule"):
        ContactDynamicsModule(ContactDynamicsConfig(), None, schedule="step")


def test_adamw_decays_the_weights_apart_from_the_gradient():
    module = ContactDynamicsModule(ContactDynamicsConfig(), None, weight_decay=0.05, optimizer="adamw")
    opt = module.configure_optimizers()
    assert isinstance(opt, torch.optim.AdamW) and opt.param_groups[0]["weight_decay"] == 0.05
    with pytest.raises(ContactkitError, match="optim.optimizer"):
        ContactDynamicsModule(ContactDynamicsConfig(), None, optimizer="sgd")


def test_metrics_split_transitions_into_make_and_break():
    import numpy as np

    from contactkit.train.contact_dynamics import metrics_from_predictions

    true = np.array([[0, 1], [0, 1], [1, 0], [1, 1], [0, 0]], bool)
    pred = np.array([[0, 1], [0, 0], [1, 0], [1, 1], [0, 0]], bool)
    zeros = np.zeros(true.shape)
    m = metrics_from_predictions({"contact_true": true, "contact_pred": pred, "line_err": zeros,
                                  "line_err_E": zeros})
    step1 = m["per_step"][1]
    assert (step1["make_windows"], step1["make_accuracy"]) == (2, 0.5)
    assert (step1["break_windows"], step1["break_accuracy"]) == (1, 1.0)
    assert "make_windows" not in m["per_step"][0]
