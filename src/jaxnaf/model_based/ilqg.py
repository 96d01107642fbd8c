"""One KL-constrained iLQG step on time-varying linear-Gaussian dynamics (paper 3, 8.1; GPS).

Cost = -reward. The step's cost at t is c_t(x_t, u_t) = -r(x_t, u_t, F_t [x_t; u_t] + f_t):
the reward composed with the fitted mean dynamics (the tasks' rewards read x_{t+1}), and
its quadratic expansion (jax.hessian, in absolute coordinates) is averaged over samples:

    c_t(xu) ~ 1/2 xu^T C_t xu + c_t^T xu + const.

The backward pass, t = T-1 .. 0, is one reversed `lax.scan` carrying (V_xx, V_x):

    Q_tt = C_t + F_t^T V_xx F_t ;  q_t = c_t + F_t^T (V_x + V_xx f_t)
    K_t = -Q_uu^-1 Q_ux ;  k_t = -Q_uu^-1 q_u ;  S_t = Q_uu^-1
    V_xx = Q_xx + Q_xu K_t ;  V_x = q_x + Q_xu k_t

and the controller is u = K_t x + k_t + chol(S_t) eps. The trust region adds the previous
controller's log-density with dual variable eta (C~ = C / eta + [[Kb^T Pb Kb, -Kb^T Pb],
[-Pb Kb, Pb]], c~ = c / eta + [Kb^T Pb kb; -Pb kb], Pb = Sb^-1); a forward pass gives the
state marginals under the model, and a bracketing search on log eta (a `lax.while_loop`)
brings sum_t KL(new || previous) to within 10% of kl_step * T. Where Q_uu is not positive
definite, eta is raised (+1e-4, doubling) until it is.

Without the KL term this is exactly finite-horizon discrete-time LQR.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp


class Controller(NamedTuple):
  """u_t = K_t x_t + k_t + chol_S_t eps."""

  K: jax.Array  # [T, du, dx]
  k: jax.Array  # [T, du]
  S: jax.Array  # [T, du, du] covariance
  chol_S: jax.Array  # [T, du, du] its lower Cholesky factor
  inv_S: jax.Array  # [T, du, du] precision P = S^-1


class Backward(NamedTuple):
  controller: Controller
  V_xx: jax.Array  # [T, dx, dx] value Hessians, V_xx[t] of the cost-to-go from t
  V_x: jax.Array  # [T, dx]
  ok: jax.Array  # [] bool: Q_uu positive definite at every t


class StepInfo(NamedTuple):
  eta: jax.Array  # [] dual variable found
  kl: jax.Array  # [] sum_t KL(new || previous) at that eta
  iterations: jax.Array  # [] int32, dual-search iterations
  converged: jax.Array  # [] bool, |kl - eps| < 0.1 eps


def controller_from(K, k, S) -> Controller:
  chol = jnp.linalg.cholesky(S)
  eye = jnp.broadcast_to(jnp.eye(S.shape[-1], dtype=S.dtype), S.shape)
  inv_S = jax.scipy.linalg.cho_solve((chol, True), eye)
  return Controller(K, k, S, chol, inv_S)


def initial_controller(T: int, dx: int, du: int, variance: float, dtype=jnp.float32):
  """K = 0, k = 0, S = variance * I: zero-mean Gaussian exploration, the first 'previous'
  controller of the trust region (GPS's init_lqr with no gains)."""
  eye = jnp.broadcast_to(jnp.eye(du, dtype=dtype), (T, du, du))
  return controller_from(jnp.zeros((T, du, dx), dtype), jnp.zeros((T, du), dtype),
                         variance * eye)


def act(ctrl: Controller, key: jax.Array, x: jax.Array, t: jax.Array) -> jax.Array:
  """u ~ N(K_t x + k_t, S_t). x: [dx], t: [] int -> [du]."""
  eps = jax.random.normal(key, ctrl.k.shape[-1:], x.dtype)
  return ctrl.K[t] @ x + ctrl.k[t] + ctrl.chol_S[t] @ eps


# --- the cost's quadratic expansion -------------------------------------------------


def quadratic_cost(cost_t: Callable, xu: jax.Array, ts: jax.Array, w: jax.Array | None = None):
  """Averages the second-order expansion of cost_t(xu, t) over samples, per t.

  cost_t: (xu [dx+du], t [] int) -> [].  xu: [N, T, dx+du] samples, ts: [T];
  w: optional [N, T] sample weights (0 where an episode had ended).
  Returns C: [T, dxu, dxu] and c: [T, dxu] with cost ~ 1/2 xu^T C xu + c^T xu + const,
  in absolute coordinates (the expansion point folded in).
  """
  def at(z, t):
    g = jax.grad(cost_t)(z, t)
    H = jax.hessian(cost_t)(z, t)
    return H, g - H @ z

  H, c = jax.vmap(jax.vmap(at, in_axes=(0, 0)), in_axes=(0, None))(xu, ts)
  if w is None:
    w = jnp.ones(xu.shape[:2], xu.dtype)
  wn = w / jnp.maximum(jnp.sum(w, 0, keepdims=True), 1e-12)  # [N, T]
  # Where a sample is invalid its expansion may be anything (even NaN): mask, then weigh.
  H = jnp.sum(jnp.where(w[..., None, None] > 0, H, 0.0) * wn[..., None, None], 0)
  c = jnp.sum(jnp.where(w[..., None] > 0, c, 0.0) * wn[..., None], 0)
  return 0.5 * (H + jnp.swapaxes(H, -1, -2)), c


# --- backward pass ------------------------------------------------------------------


def backward(F: jax.Array, f: jax.Array, C: jax.Array, c: jax.Array, dx: int) -> Backward:
  """The Riccati-like recursion. F: [T, dx, dx+du], f: [T, dx], C: [T, dxu, dxu], c: [T, dxu]."""
  def step(carry, inp):
    V_xx, V_x = carry
    F_t, f_t, C_t, c_t = inp
    Q = C_t + F_t.T @ V_xx @ F_t
    q = c_t + F_t.T @ (V_x + V_xx @ f_t)
    Q_uu, Q_ux, Q_xx, Q_xu = Q[dx:, dx:], Q[dx:, :dx], Q[:dx, :dx], Q[:dx, dx:]
    Q_uu = 0.5 * (Q_uu + Q_uu.T)
    L = jnp.linalg.cholesky(Q_uu)
    ok = jnp.all(jnp.isfinite(L))
    solve = lambda b: jax.scipy.linalg.cho_solve((L, True), b)  # noqa: E731
    K = -solve(Q_ux)
    k = -solve(q[dx:])
    S = solve(jnp.eye(Q_uu.shape[0], dtype=Q.dtype))
    V_xx = Q_xx + Q_xu @ K
    V_xx = 0.5 * (V_xx + V_xx.T)
    V_x = q[:dx] + Q_xu @ k
    return (V_xx, V_x), (K, k, 0.5 * (S + S.T), Q_uu, V_xx, V_x, ok)

  dtype = F.dtype
  init = (jnp.zeros((dx, dx), dtype), jnp.zeros(dx, dtype))
  _, (K, k, S, Q_uu, V_xx, V_x, ok) = jax.lax.scan(step, init, (F, f, C, c), reverse=True)
  chol = jnp.linalg.cholesky(S)
  ctrl = Controller(K, k, S, chol, 0.5 * (Q_uu + jnp.swapaxes(Q_uu, -1, -2)))
  return Backward(ctrl, V_xx, V_x, jnp.all(ok))


def augmented_cost(C, c, prev: Controller, eta):
  """C / eta plus the previous controller's negative log-density (up to a constant)."""
  Kb, kb, Pb = prev.K, prev.k, prev.inv_S
  KtP = jnp.swapaxes(Kb, -1, -2) @ Pb  # [T, dx, du]
  top = jnp.concatenate([KtP @ Kb, -KtP], -1)
  bottom = jnp.concatenate([-(Pb @ Kb), Pb], -1)
  C_kl = jnp.concatenate([top, bottom], -2)
  c_kl = jnp.concatenate([jnp.einsum("tij,tj->ti", KtP, kb), -jnp.einsum("tij,tj->ti", Pb, kb)],
                         -1)
  return C / eta + C_kl, c / eta + c_kl


# --- forward pass and KL ------------------------------------------------------------


def forward(F, f, N, x0_mu, x0_sigma, ctrl: Controller):
  """State marginals under the model and controller: mu [T, dx], Sigma [T, dx, dx]."""
  def step(carry, inp):
    mu, sigma = carry
    F_t, f_t, N_t, K, k, S = inp
    mu_u = K @ mu + k
    s_xu = jnp.concatenate([
        jnp.concatenate([sigma, sigma @ K.T], 1),
        jnp.concatenate([K @ sigma, K @ sigma @ K.T + S], 1)], 0)
    mu_next = F_t @ jnp.concatenate([mu, mu_u]) + f_t
    sigma_next = F_t @ s_xu @ F_t.T + N_t
    return (mu_next, 0.5 * (sigma_next + sigma_next.T)), (mu, sigma)

  _, (mu, sigma) = jax.lax.scan(step, (x0_mu, x0_sigma),
                                (F, f, N, ctrl.K, ctrl.k, ctrl.S))
  return mu, sigma


def kl_divergence(new: Controller, prev: Controller, mu, sigma) -> jax.Array:
  """KL_t(new || prev) expected under x ~ N(mu_t, Sigma_t): [T]."""
  du = new.k.shape[-1]
  logdet = lambda chol: 2.0 * jnp.sum(jnp.log(jnp.diagonal(chol, axis1=-2, axis2=-1)), -1)  # noqa: E731
  dK = prev.K - new.K
  dk = prev.k - new.k
  Pb = prev.inv_S
  dKt_P_dK = jnp.swapaxes(dK, -1, -2) @ Pb @ dK
  tr = lambda a: jnp.trace(a, axis1=-2, axis2=-1)  # noqa: E731
  return 0.5 * (logdet(prev.chol_S) - logdet(new.chol_S) - du + tr(Pb @ new.S)
                + jnp.einsum("ti,tij,tj->t", dk, Pb, dk)
                + jnp.einsum("ti,tij,tj->t", mu, dKt_P_dK, mu)
                + tr(dKt_P_dK @ sigma)
                + 2.0 * jnp.einsum("ti,tij,tjk,tk->t", dk, Pb, dK, mu))


# --- one step -----------------------------------------------------------------------


def solve_eta(F, f, C, c, prev: Controller, eta, dx: int, max_fixes: int = 60):
  """The backward pass at eta, raising eta (+1e-4, doubling) while Q_uu is not PD."""
  def run(e):
    Ca, ca = augmented_cost(C, c, prev, e)
    return backward(F, f, Ca, ca, dx)

  def cond(carry):
    i, _, _, res = carry
    return (~res.ok) & (i < max_fixes)

  def body(carry):
    i, e, delta, _ = carry
    e = e + delta
    return i + 1, e, 2.0 * delta, run(e)

  first = run(eta)
  _, eta, _, res = jax.lax.while_loop(
      cond, body, (jnp.zeros((), jnp.int32), eta, jnp.asarray(1e-4, eta.dtype), first))
  return eta, res


def step(model, C, c, prev: Controller, eta0, kl_step, max_iterations: int = 50,
         eta_bounds=(1e-8, 1e16)):
  """One iLQG step: the controller whose KL from `prev` is kl_step * T (within 10%).

  model: a dynamics.LinearGaussian (F, f, N, x0_mu, x0_sigma). C, c: the cost expansion.
  Returns (Controller, StepInfo).
  """
  F, f, N = model.F, model.f, model.N
  T, dx = f.shape
  dtype = F.dtype
  eps = kl_step * T
  lo, hi = (jnp.asarray(b, dtype) for b in eta_bounds)

  def evaluate(eta):
    eta, res = solve_eta(F, f, C, c, prev, eta, dx)
    mu, sigma = forward(F, f, N, model.x0_mu, model.x0_sigma, res.controller)
    return eta, res.controller, jnp.sum(kl_divergence(res.controller, prev, mu, sigma))

  def cond(carry):
    i, _, _, _, _, _, done = carry
    return (i < max_iterations) & ~done

  def body(carry):
    i, eta, lo, hi, _, _, _ = carry
    eta, ctrl, kl = evaluate(eta)
    # A non-finite KL (the state marginals blew up under an unstable model) means the step
    # went too far: treat it as too large, so eta rises.
    con = jnp.where(jnp.isfinite(kl), kl - eps, jnp.inf)
    done = jnp.abs(con) < 0.1 * eps
    # KL too small: eta too large, so it is an upper bound; and the reverse.
    hi = jnp.where(con < 0, eta, hi)
    lo = jnp.where(con < 0, lo, eta)
    geom = jnp.sqrt(lo * hi)
    nxt = jnp.where(con < 0, jnp.maximum(geom, 0.1 * hi), jnp.minimum(geom, 10.0 * lo))
    nxt = jnp.where(done, eta, nxt)
    return i + 1, nxt, lo, hi, ctrl, kl, done

  eta0 = jnp.clip(jnp.asarray(eta0, dtype), lo, hi)
  _, ctrl0, kl0 = jax.eval_shape(evaluate, eta0)
  zeros = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), (ctrl0, kl0))
  i, eta, _, _, ctrl, kl, done = jax.lax.while_loop(
      cond, body, (jnp.zeros((), jnp.int32), eta0, lo, hi, zeros[0], zeros[1],
                   jnp.zeros((), bool)))
  return ctrl, StepInfo(eta, kl, i, done)
