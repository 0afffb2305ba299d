"""TorchRL's DQNLoss without its per-call TensorDict plumbing.

`DQNLoss.forward` clones the batch, swaps the online and then the target parameters into the
value network (`to_module`) and runs the QValueActor's TensorDict modules twice: ~1 ms per
update at batch 16 on one core, as much as a forward pass of the network. `LeanDQNLoss` keeps
DQNLoss's parameters, target parameters (so `HardUpdate` and checkpoints are unchanged), TD(0)
value estimator and loss helpers, and computes the same operations in the same order on plain
tensors: the loss and its gradients are bitwise those of `DQNLoss.forward` (tested).
"""

from __future__ import annotations

import copy

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.objectives import DQNLoss
from torchrl.objectives.utils import _select_action_value, distance_loss


class LeanDQNLoss(DQNLoss):
    """`DQNLoss(actor, delay_value=True, action_space="categorical")` for a QValueActor whose
    module is `net(grid, ego) -> action values`; plain DQN, uniform replay (no priorities)."""

    def __init__(self, actor, **kwargs) -> None:
        super().__init__(actor, delay_value=True, action_space="categorical", **kwargs)
        # The online network (the actor's, trained in place) and a copy whose weights are the
        # target parameters' own tensors, both kept out of the module tree: `parameters()` and
        # `state_dict()` stay DQNLoss's, so checkpoints of either class load into the other.
        online = actor.module[0].module
        object.__setattr__(self, "_online", online)
        object.__setattr__(self, "_target", _sharing(online, self._target_params()))

    def _target_params(self) -> dict[str, torch.Tensor]:
        # read from _modules: the attribute warns until HardUpdate has been attached
        flat = self._modules["target_value_network_params"].flatten_keys(".")
        prefix = "module.0.module."
        return {k.removeprefix(prefix): v for k, v in flat.items()}

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        pred_val = self._online(tensordict.get("grid"), tensordict.get("ego"))
        pred_val_index = _select_action_value("categorical", tensordict.get("action"), pred_val)
        with torch.no_grad():
            next_val = self._target(
                tensordict.get(("next", "grid")), tensordict.get(("next", "ego"))
            )
            next_value = _select_action_value(
                "categorical", next_val.argmax(-1), next_val, keepdim=True
            )
        target_value = self.value_estimator.value_estimate(
            tensordict, next_value=next_value
        ).squeeze(-1)
        loss = distance_loss(pred_val_index, target_value, self.loss_function)
        return TensorDict(loss=self._reduce_loss(loss))

    def load_state_dict(self, *args, **kwargs):
        out = super().load_state_dict(*args, **kwargs)
        _share(self._target, self._target_params())  # in case loading replaced a tensor
        return out


def _sharing(net: nn.Module, params: dict[str, torch.Tensor]) -> nn.Module:
    target = copy.deepcopy(net).requires_grad_(False)
    _share(target, params)
    return target


def _share(net: nn.Module, params: dict[str, torch.Tensor]) -> None:
    """Make each of net's parameters a (non-persistent) buffer that is `params`' tensor."""
    for name, tensor in params.items():
        owner, _, leaf = name.rpartition(".")
        module = net.get_submodule(owner)
        if hasattr(module, leaf):
            delattr(module, leaf)  # nn.Module drops it from its parameters or buffers
        module.register_buffer(leaf, tensor, persistent=False)
