"""Adam over one contiguous buffer: torch's Adam step, gradient clip included, in a dozen tensor ops.

torch's Adam (``foreach=True``) and ``clip_grad_norm_`` run their elementwise ops once per
parameter tensor; on a CPU and networks of Rainbow's size (18 tensors, 10^5 weights) the
per-operation overhead is most of the optimiser's time. :class:`FlatAdam` moves a module's
parameters, their gradients and Adam's moments into one flat buffer each (the parameters become
views of it) and runs the same elementwise arithmetic once over the whole buffer. The weights it
gives are those of ``torch.optim.Adam(foreach=True)`` plus ``clip_grad_norm_`` bit for bit (a unit
test checks it), and its ``state_dict`` is Adam's, so checkpoints load either way.

It needs a gradient for every parameter at every step (dense networks whose every weight is in
the loss); a parameter without one is an error rather than a silent difference from torch (whose
Adam skips it). The gradients are copied into the flat buffer once per step (one ``cat``). It has
one parameter group, no step hooks and no LR scheduler support, and the module's parameters must
stay views of the buffer (build it after ``.to(device)``; a replaced ``param.data`` is an error).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn


def _undecorated(method: Any) -> Any:
    """``method`` without torch's ``_disable_dynamo`` wrapper, whose first call imports
    ``torch._dynamo`` (1-2 s, in a run's clock). Outside ``torch.compile`` the wrapper changes
    nothing else. Any other wrapper (another torch) is kept."""
    code = getattr(method, "__code__", None)
    if code is not None and code.co_qualname == "_disable_dynamo.<locals>.inner" and hasattr(method, "__wrapped__"):
        return method.__wrapped__
    return method


_ADD_PARAM_GROUP = _undecorated(torch.optim.Optimizer.add_param_group)
_STATE_DICT = _undecorated(torch.optim.Optimizer.state_dict)
_LOAD_STATE_DICT = _undecorated(torch.optim.Optimizer.load_state_dict)


class FlatAdam(torch.optim.Adam):
    """``torch.optim.Adam`` over one module's parameters held in one flat buffer (see the module doc).

    Use :meth:`clip_and_step` (or :func:`cea_ros.core.updates.optimizer_step`, which calls it) after
    ``backward``.
    """

    def __init__(
        self, module: nn.Module, lr: float, betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8
    ) -> None:
        params = [p for p in module.parameters() if p.requires_grad]
        if not params:
            raise ValueError("FlatAdam needs a module with trainable parameters")
        super().__init__(params, lr=lr, betas=betas, eps=eps, foreach=True)
        dev, dtype = params[0].device, params[0].dtype
        if any(p.device != dev or p.dtype != dtype for p in params):
            raise ValueError("FlatAdam needs every parameter on one device with one dtype")
        self._module = module
        self._params = params
        n = sum(p.numel() for p in params)
        self._flat = torch.empty(n, device=dev, dtype=dtype)
        self._grad = torch.zeros(n, device=dev, dtype=dtype)
        self._exp_avg = torch.zeros(n, device=dev, dtype=dtype)
        self._exp_avg_sq = torch.zeros(n, device=dev, dtype=dtype)
        self._steps: list[torch.Tensor] = []  # Adam's per-parameter step counters (all equal)
        self._spans: list[tuple[int, int]] = []
        off = 0
        with torch.no_grad():
            for p in params:
                k = p.numel()
                self._flat[off : off + k].copy_(p.reshape(-1))
                p.data = self._flat[off : off + k].view_as(p)
                self._spans.append((off, k))
                off += k
        self._grad_views = [self._grad[o : o + k].view_as(p) for p, (o, k) in zip(params, self._spans)]
        self._param_ptrs = [self._flat[o : o + k].data_ptr() for o, k in self._spans]

    def add_param_group(self, param_group: dict[str, Any]) -> None:
        """torch's, while building; afterwards an error (the flat buffer holds one module's parameters)."""
        if hasattr(self, "_flat"):
            raise ValueError("FlatAdam has one parameter group (its module's); build another optimiser for more")
        _ADD_PARAM_GROUP(self, param_group)

    def state_dict(self) -> dict[str, Any]:
        """torch's Adam ``state_dict`` (without importing ``torch._dynamo``)."""
        state: dict[str, Any] = _STATE_DICT(self)
        return state

    def _view(self, buf: torch.Tensor, i: int) -> torch.Tensor:
        o, k = self._spans[i]
        return buf[o : o + k].view_as(self._params[i])

    def _gather_grads(self) -> None:
        """Copy every parameter's gradient into the flat buffer and point ``.grad`` at its slice."""
        now = [p for p in self._module.parameters() if p.requires_grad]
        for i, (p, ptr) in enumerate(zip(self._params, self._param_ptrs)):
            if p.data_ptr() != ptr or i >= len(now) or now[i] is not p:
                raise RuntimeError(
                    f"FlatAdam: parameter {i} {tuple(p.shape)} no longer lives in the flat buffer (was the "
                    "module moved with .to() or loaded with assign=True after the optimiser was built?); "
                    "build the optimiser after the module is in place"
                )
        grads = [p.grad for p in self._params]
        for i, g in enumerate(grads):
            if g is None:
                p = self._params[i]
                raise RuntimeError(
                    f"FlatAdam: parameter {i} {tuple(p.shape)} got no gradient; every parameter must be in "
                    "the loss (use torch.optim.Adam for a module with unused parameters)"
                )
        views = self._grad_views
        ours = [g is not None and g.data_ptr() == v.data_ptr() for g, v in zip(grads, views)]
        if not any(ours):
            torch.cat([g.reshape(-1) for g in grads if g is not None], out=self._grad)
        else:  # some are ours already (a backward without zero_grad accumulated into them)
            for g, v, own in zip(grads, views, ours):
                if not own and g is not None:
                    v.copy_(g)
        for p, v in zip(self._params, views):
            p.grad = v

    def zero_grad(self, set_to_none: bool = True) -> None:
        """Drop the gradients (``set_to_none``, as torch) or zero the flat buffer in place."""
        if set_to_none:
            for p in self._params:
                p.grad = None
        else:
            self._grad.zero_()
            for p, v in zip(self._params, self._grad_views):
                p.grad = v

    @torch.no_grad()
    def clip_and_step(self, max_grad_norm: float) -> None:
        """``clip_grad_norm_(params, max_grad_norm)`` (when > 0), then Adam's step."""
        self._gather_grads()
        if max_grad_norm > 0:
            norms = torch._foreach_norm(self._grad_views, 2.0)
            total = torch.linalg.vector_norm(torch.stack(norms), 2.0)
            self._grad.mul_(torch.clamp(max_grad_norm / (total + 1e-6), max=1.0))
        self._adam()

    @torch.no_grad()
    def step(self, closure: Any = None) -> Any:
        """Adam's step without clipping (``closure`` is not supported)."""
        if closure is not None:
            raise ValueError("FlatAdam.step takes no closure")
        self._gather_grads()
        self._adam()
        return None

    def _adam(self) -> None:
        group = self.param_groups[0]
        if group["weight_decay"] or group["amsgrad"] or group["maximize"]:
            raise ValueError("FlatAdam supports plain Adam only (no weight decay, amsgrad or maximize)")
        lr, (beta1, beta2), eps = float(group["lr"]), group["betas"], group["eps"]
        if not self.state:
            self._adopt_state()
        torch._foreach_add_(self._steps, 1.0)
        step = self._steps[0].item()
        bias_correction1 = 1 - beta1**step
        bias_correction2 = 1 - beta2**step
        step_size = (lr / bias_correction1) * -1
        self._exp_avg.lerp_(self._grad, 1 - beta1)
        self._exp_avg_sq.mul_(beta2)
        self._exp_avg_sq.addcmul_(self._grad, self._grad, value=1 - beta2)
        denom = self._exp_avg_sq.sqrt()
        denom.div_(bias_correction2**0.5)
        denom.add_(eps)
        self._flat.addcdiv_(self._exp_avg, denom, value=step_size)
        # written through the buffer, so autograd would not see it: a graph built before this step
        # must fail on backward, as with torch's Adam
        torch.autograd.graph.increment_version(self._params)

    def _adopt_state(self) -> None:
        """Point Adam's per-parameter state at the flat buffers (copying any loaded values in)."""
        steps = {float(self.state[p]["step"]) for p in self._params if "step" in self.state.get(p, {})}
        partial = any("exp_avg" not in self.state.get(p, {}) for p in self._params)
        if len(steps) > 1 or (steps and partial):
            raise ValueError(
                "FlatAdam: this optimiser state has per-parameter step counts that differ (or parameters "
                "without state); load it into torch.optim.Adam instead"
            )
        step = steps.pop() if steps else 0.0
        self._steps = []
        for i, p in enumerate(self._params):
            st = self.state[p]
            m, v = self._view(self._exp_avg, i), self._view(self._exp_avg_sq, i)
            if "exp_avg" in st:
                m.copy_(st["exp_avg"])
                v.copy_(st["exp_avg_sq"])
            else:
                m.zero_()
                v.zero_()
            st.update(step=torch.tensor(step), exp_avg=m, exp_avg_sq=v)
            self._steps.append(st["step"])

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Adam's ``load_state_dict``, then the loaded moments copied into the flat buffers."""
        _LOAD_STATE_DICT(self, state_dict)
        if self.state:
            self._adopt_state()
        else:
            self._exp_avg.zero_()
            self._exp_avg_sq.zero_()
            self._steps = []
