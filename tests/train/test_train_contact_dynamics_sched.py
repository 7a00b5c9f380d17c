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
