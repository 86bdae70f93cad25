"""Training an ensemble to convergence inside jit: the model player's best response (thesis §5.4).

MBPO-style early stopping: a holdout set drawn uniformly from the valid rows, minibatch epochs
over each member's bootstrap resample of the other valid rows, and a stop once no member has
improved its holdout score (`stop_metric`: the Gaussian NLL, or MBPO's and MBCD's code's MSE of
the mean) by more than `min_improvement` (relative) for `patience` epochs, or at `max_epochs`.
As in MBPO a member's reference score moves only on such an improvement, so slow steady progress
still adds up; improvements are relative to |reference| (NLL can be negative). Each member
returns its parameters of least holdout score over all epochs, the warm start included, and the
returned state carries their holdout MSE (for elites) and the combined Gaussian's calibration on
the holdout (per output, the mean squared standardised residual: 1 when its variance is right).
An epoch visits every training row, or, past `max_epoch_rows` of them, that many uniform draws:
bounded work per fit as D grows (the quick preset's all-data CUSUM fit; the thesis preset visits
every row).

Data come as R rows (R static) with a validity mask, so one compiled `fit` serves D_sub
(`d_sub(buf, M)`) and all of D (`all_valid(buf)`); rows outside the mask never reach any
computation.

Layout (chosen for GPU, where every iteration of a dynamic-length loop costs a device-to-host
sync while a static-length scan does not): an epoch-level `while_loop` (one sync per epoch), and
inside it the epoch's minibatches, ceil(n_epoch / batch_size) of them (the last one part-filled,
its missing rows weighted 0). An epoch of at most `scan_batches` minibatches (D_sub: 4096 rows,
13 minibatches) is one static `lax.scan` over its capacity, the steps past its end computed but
masked (no parameter or Adam update); a longer one (all of D_z) runs static scans of
`scan_batches` steps by a `fori_loop`, then its remainder one step at a time, so no step is
padded (H100, 60000 rows, 215 minibatches: 3.5% faster than padding the last scan). 0 makes the
scan an epoch's whole capacity (always masked). `jax.vmap` batches the loops; a seed whose loop
has ended keeps its carry (JAX selects the old carry where a batched loop's predicate is false).
"""
from __future__ import annotations

import dataclasses
import functools
import math
from typing import Callable

import jax
import jax.numpy as jnp
import optax
from flax import struct

from gmbcd_jax.buffers import RingBuffer, Transition, recent_indices
from gmbcd_jax.models.ensemble import (VAR_EPS, EnsembleConfig, EnsembleState, combine,
                                       fit_normalizer, gaussian_nll, member_apply, member_apply_each,
                                       model_inputs, model_targets, squared_error)
from gmbcd_jax.validation import ConfigError, check_choice, check_number

STOP_METRICS = ("nll", "mse")


@dataclasses.dataclass(frozen=True)
class FitConfig:
    """Static settings of one convergence fit (MBPO defaults; lr from thesis Appendix B)."""
    lr: float = 1e-3
    batch_size: int = 256
    holdout_ratio: float = 0.2
    max_holdout: int = 5000
    patience: int = 5             # E epochs without a significant improvement
    min_improvement: float = 0.01  # relative to the member's reference holdout NLL
    max_epochs: int = 100
    bootstrap: bool = True        # each member trains on its own resample of the training rows
    logvar_penalty: float = 0.01  # weight of sum(max_logvar) - sum(min_logvar)
    scan_batches: int = 16        # minibatches per static inner scan; 0 = a whole epoch
    max_epoch_rows: int = 0       # training rows an epoch visits (uniform draws past it); 0 = all
    stop_metric: str = "mse"      # holdout score for stopping and the best parameters: STOP_METRICS

    def validate(self, where: str = "fit.") -> None:
        check_number(f"{where}lr", self.lr, lo=0, lo_open=True)
        check_number(f"{where}batch_size", self.batch_size, lo=1, integer=True)
        check_number(f"{where}holdout_ratio", self.holdout_ratio, lo=0, hi=1, lo_open=True,
                     hi_open=True)
        check_number(f"{where}max_holdout", self.max_holdout, lo=1, integer=True)
        check_number(f"{where}patience", self.patience, lo=1, integer=True)
        check_number(f"{where}min_improvement", self.min_improvement, lo=0)
        check_number(f"{where}max_epochs", self.max_epochs, lo=1, integer=True)
        if not isinstance(self.bootstrap, bool):
            raise ConfigError(f"{where}bootstrap", self.bootstrap, "must be true or false")
        check_number(f"{where}logvar_penalty", self.logvar_penalty, lo=0)
        check_number(f"{where}scan_batches", self.scan_batches, lo=0, integer=True)
        check_number(f"{where}max_epoch_rows", self.max_epoch_rows, lo=0, integer=True)
        check_choice(f"{where}stop_metric", self.stop_metric, STOP_METRICS)

    def split_sizes(self, n):
        """(holdout rows, training rows) for n valid rows; works on ints and traced arrays.

        n < 2 gives (0, 0): nothing to train on. Otherwise at least one holdout row."""
        if isinstance(n, int):
            hold = min(max(math.floor(self.holdout_ratio * n), 1), self.max_holdout) if n >= 2 else 0
            return hold, (n - hold if hold else 0)
        hold = jnp.clip(jnp.floor(self.holdout_ratio * n).astype(jnp.int32), 1, self.max_holdout)
        hold = jnp.where(n >= 2, hold, 0)
        return hold, jnp.where(hold > 0, n - hold, 0)


@struct.dataclass
class FitInfo:
    epochs: jax.Array            # int32: training epochs run
    holdout_nll: jax.Array       # [N] holdout NLL per member of the returned params
    holdout_mse: jax.Array       # [N] holdout MSE per member of the returned params
    history: jax.Array           # [max_epochs + 1, N] holdout score (stop_metric) before training
                                 # and after each epoch (NaN past `epochs`)
    train_nll: jax.Array         # [N] mean minibatch NLL over the last epoch
    n_train: jax.Array           # int32: training rows
    n_holdout: jax.Array         # int32: holdout rows
    holdout: jax.Array           # bool [R]: rows used as holdout


def d_sub(buf: RingBuffer, m: int) -> tuple[Transition, jax.Array]:
    """The m most recent transitions of buf (oldest first) and their validity mask."""
    idx, mask = recent_indices(buf, m)
    return jax.tree.map(lambda d: d[idx], buf.data), mask


def all_valid(buf: RingBuffer) -> tuple[Transition, jax.Array]:
    """Every valid transition of buf, as `capacity` rows with a validity mask."""
    return d_sub(buf, buf.capacity)


def ensemble_loss(ens_cfg: EnsembleConfig, fit_cfg: FitConfig, params, normalizer, x, y, w):
    """Training loss of all members and each member's mean NLL (weight decay is the optimiser's).

    x [N, B, in], y [N, B, out], w [B] row weights (0 = padding). Loss = sum over members of the
    weighted mean Gaussian NLL (eq. 5) + logvar_penalty * (sum max_logvar - sum min_logvar)."""
    mean, logvar = member_apply_each(ens_cfg, params, normalizer, x)
    nll = (gaussian_nll(mean, logvar, y) * w).sum(-1) / jnp.maximum(w.sum(), 1.0)
    p = params["params"]
    loss = nll.sum() + fit_cfg.logvar_penalty * (p["max_logvar"].sum() - p["min_logvar"].sum())
    return loss, nll


def fit_optimizer(ens_cfg: EnsembleConfig, fit_cfg: FitConfig) -> optax.GradientTransformation:
    """Adam on the loss plus each Dense layer's L2 decay: d/2 ||kernel||^2 (biases undecayed)."""
    def only(layer):
        return lambda params: jax.tree_util.tree_map_with_path(
            lambda path, _: path[-2:] == (jax.tree_util.DictKey(f"Dense_{layer}"),
                                          jax.tree_util.DictKey("kernel")), params)
    decays = [optax.add_decayed_weights(d, mask=only(i)) for i, d in enumerate(ens_cfg.layer_decays) if d]
    return optax.chain(*decays, optax.adam(fit_cfg.lr))


def _select(pred, new, old):
    return jax.tree.map(lambda a, b: jnp.where(pred, a, b), new, old)


def _select_members(pred, new, old):
    """Per-member choice: pred [N] against leaves with leading axis N."""
    return jax.tree.map(
        lambda a, b: jnp.where(pred.reshape(pred.shape + (1,) * (a.ndim - 1)), a, b), new, old)


def _random_order(key, valid):
    """Positions along the last axis, valid ones first in uniformly random order."""
    u = jax.random.uniform(key, valid.shape)
    return jnp.argsort(jnp.where(valid, u, 2.0), axis=-1)


def make_fit(ens_cfg: EnsembleConfig, fit_cfg: FitConfig) -> Callable:
    """Returns pure `fit(key, state, data, mask) -> (EnsembleState, FitInfo)` (jit/vmap-able).

    data: Transition with R rows; mask: bool [R] valid rows. Warm-starts from state.params, refits
    the normaliser on the training rows; with fewer than 2 valid rows, returns state unchanged."""
    ens_cfg.validate()
    fit_cfg.validate()
    opt = fit_optimizer(ens_cfg, fit_cfg)
    n_mem, bs = ens_cfg.n_members, fit_cfg.batch_size
    grad_fn = jax.value_and_grad(
        lambda p, nz, x, y, w: ensemble_loss(ens_cfg, fit_cfg, p, nz, x, y, w), has_aux=True)

    def fit(key, state: EnsembleState, data: Transition, mask: jax.Array):
        rows = mask.shape[0]
        hold_cap, train_cap = fit_cfg.split_sizes(rows)          # static bounds
        train_cap = max(train_cap, 1)
        epoch_cap = min(train_cap, fit_cfg.max_epoch_rows or train_cap)
        n_steps = -(-epoch_cap // bs)                             # minibatches of a full epoch
        chunk = n_steps if fit_cfg.scan_batches == 0 else min(fit_cfg.scan_batches, n_steps)

        x = jnp.where(mask[:, None], model_inputs(data.obs, data.action), 0.0)
        y = jnp.where(mask[:, None], model_targets(data.obs, data.reward, data.next_obs), 0.0)
        n_valid = mask.sum().astype(jnp.int32)
        n_hold, n_train = fit_cfg.split_sizes(n_valid)
        n_hold, n_train = jnp.minimum(n_hold, hold_cap), jnp.minimum(n_train, train_cap)
        k_split, k_boot, k_loop = jax.random.split(key, 3)

        order = _random_order(k_split, mask)                      # valid rows first
        rank = jnp.zeros(rows, jnp.int32).at[order].set(jnp.arange(rows, dtype=jnp.int32))
        is_hold = rank < n_hold
        is_train = (rank >= n_hold) & (rank < n_hold + n_train)
        normalizer = fit_normalizer(x, is_train)

        hold_pos = order[:hold_cap]
        x_hold, y_hold = x[hold_pos], y[hold_pos]
        hold_w = jnp.arange(hold_cap) < n_hold

        per_row = lambda e: jnp.where(hold_w, e, 0.0).sum(-1) / jnp.maximum(n_hold, 1)

        def holdout(params):
            """{"nll", "mse"}: [N] holdout NLL and MSE of each member."""
            mean, logvar = member_apply(ens_cfg, params, normalizer, x_hold)
            return {"nll": per_row(gaussian_nll(mean, logvar, y_hold)),
                    "mse": per_row(squared_error(mean, y_hold))}

        def calibration(params):
            """[out_dim] holdout mean of the squared standardised residual of the combined Gaussian."""
            mean, logvar = member_apply(ens_cfg, params, normalizer, x_hold)
            mu, var = combine(mean, jnp.exp(logvar))
            return per_row(((y_hold - mu) ** 2 / (var + VAR_EPS)).T)

        train_pos = order[jnp.minimum(n_hold + jnp.arange(train_cap), rows - 1)]
        if fit_cfg.bootstrap:
            draw = jax.random.randint(k_boot, (n_mem, train_cap), 0, jnp.maximum(n_train, 1))
            members_pos = train_pos[draw]
        else:
            members_pos = jnp.broadcast_to(train_pos, (n_mem, train_cap))
        in_epoch = jnp.arange(train_cap) < n_train
        n_epoch = jnp.minimum(n_train, epoch_cap)                 # rows each epoch trains on
        step_w = (jnp.arange(n_steps * bs) < n_epoch).astype(x.dtype).reshape(n_steps, bs)
        n_real = -(-n_epoch // bs)                                # minibatches of this epoch

        def sgd_step(carry, inp, masked=False):
            params, opt_state, nll_sum = carry
            pos, w = inp                                          # [N, B], [B]
            (_, nll), grads = grad_fn(params, normalizer, x[pos], y[pos], w)
            updates, new_opt = opt.update(grads, opt_state, params)
            new_params = optax.apply_updates(params, updates)
            if masked:  # a step past the epoch's end leaves parameters and moments as they were
                active = w[0] > 0
                new_params, new_opt = _select(active, new_params, params), _select(active, new_opt, opt_state)
            return (new_params, new_opt, nll_sum + nll * w.sum()), None

        def epoch_rows(key):
            """[N, epoch_cap] positions into members_pos: every training row in random order
            (past n_train: padding), or, with more rows than max_epoch_rows, uniform draws."""
            perm = _random_order(key, jnp.broadcast_to(in_epoch[:epoch_cap], (n_mem, epoch_cap)))
            if epoch_cap == train_cap:
                return perm
            draws = jax.random.randint(jax.random.fold_in(key, 1), (n_mem, epoch_cap), 0,
                                       jnp.maximum(n_train, 1))
            return jnp.where(n_train <= epoch_cap, perm, draws)

        def epoch(c):
            perm = epoch_rows(jax.random.fold_in(k_loop, c["epoch"]))
            pos = jnp.take_along_axis(members_pos, perm, axis=1)
            pos = jnp.pad(pos, ((0, 0), (0, n_steps * bs - epoch_cap)))
            pos = pos.reshape(n_mem, n_steps, bs).swapaxes(0, 1)   # [n_steps, N, B]

            carry = (c["params"], c["opt"], jnp.zeros(n_mem))
            if chunk == n_steps:  # one static scan, masked past the epoch's end
                carry = jax.lax.scan(functools.partial(sgd_step, masked=True), carry, (pos, step_w))[0]
            else:  # static scans of full chunks, then the remainder step by step
                def run_chunk(i, carry):
                    sl = lambda a: jax.lax.dynamic_slice_in_dim(a, i * chunk, chunk)
                    return jax.lax.scan(sgd_step, carry, (sl(pos), sl(step_w)))[0]

                n_full = n_real // chunk
                carry = jax.lax.fori_loop(0, n_full, run_chunk, carry)
                carry = jax.lax.fori_loop(n_full * chunk, n_real,
                                          lambda i, carry: sgd_step(carry, (pos[i], step_w[i]))[0], carry)
            params, opt_state, nll_sum = carry

            scores = holdout(params)
            h = scores[fit_cfg.stop_metric]
            better = h < c["best"][fit_cfg.stop_metric]
            significant = c["ref"] - h > fit_cfg.min_improvement * jnp.abs(c["ref"])
            return dict(
                epoch=c["epoch"] + 1, params=params, opt=opt_state,
                best_params=_select_members(better, params, c["best_params"]),
                best=_select(better, scores, c["best"]), ref=jnp.where(significant, h, c["ref"]),
                since=jnp.where(significant.any(), 0, c["since"] + 1),
                history=c["history"].at[c["epoch"] + 1].set(h),
                train=nll_sum / jnp.maximum(n_epoch, 1))

        def running(c):
            return (c["epoch"] < fit_cfg.max_epochs) & (c["since"] < fit_cfg.patience) & (n_train > 0)

        scores0 = holdout(state.params)
        h0 = scores0[fit_cfg.stop_metric]
        init = dict(epoch=jnp.int32(0), params=state.params, opt=opt.init(state.params),
                    best_params=state.params, best=scores0, ref=h0, since=jnp.int32(0),
                    history=jnp.full((fit_cfg.max_epochs + 1, n_mem), jnp.nan).at[0].set(h0),
                    train=jnp.full(n_mem, jnp.nan))
        out = jax.lax.while_loop(running, epoch, init)
        best = out["best"]
        trained = EnsembleState(params=out["best_params"], normalizer=normalizer, holdout_mse=best["mse"],
                                calibration=calibration(out["best_params"]))
        info = FitInfo(epochs=out["epoch"], holdout_nll=best["nll"], holdout_mse=best["mse"],
                       history=out["history"], train_nll=out["train"], n_train=n_train,
                       n_holdout=n_hold, holdout=is_hold)
        return _select(n_train > 0, trained, state), info

    return fit
