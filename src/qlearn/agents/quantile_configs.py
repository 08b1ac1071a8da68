"""The quantile family's configs: QR-DQN and IQN are DQN with a quantile value head
(``qlearn.core.value_heads``), so each is ``DQNConfig`` (double Q, n-step returns,
prioritised replay, dueling, every replay and exploration option) plus the fields of its
head. Nothing here imports JAX."""

from __future__ import annotations

from dataclasses import dataclass

from qlearn.agents.configs import DQNConfig
from qlearn.core.choices import RISK_DISTORTIONS
from qlearn.errors import check_choices, check_ints, check_positive, is_number, require


@dataclass(frozen=True)
class QRDQNConfig(DQNConfig):
    """QR-DQN (Dabney et al. 2018, "Distributional Reinforcement Learning with Quantile
    Regression"): every DQN option, and the return distribution of each action as
    ``num_quantiles`` quantile values at the fixed fractions tau_i = (2i + 1) / (2N),
    learnt by the quantile-regression Huber loss to the (double, n-step) target's
    quantiles; Q is their mean. The paper uses N = 200 on Atari. C51's fields
    (distributional, num_atoms, v_min, v_max) and ``loss`` are unused; the defaults are
    DQN's CartPole defaults.

    Attributes:
      num_quantiles: N, the quantiles per action (>= 1).
      kappa: the Huber threshold of the quantile loss (> 0; the paper's 1).
    """

    num_quantiles: int = 51
    kappa: float = 1.0

    @property
    def value_head(self) -> str:
        return "quantile"

    def validate(self) -> None:
        """DQN's checks, the quantile head's fields and the refused combinations."""
        super().validate()
        check_ints(self, ("num_quantiles",))
        check_positive(self, ("kappa",))


@dataclass(frozen=True)
class IQNConfig(DQNConfig):
    """IQN (Dabney et al. 2018, "Implicit Quantile Networks for Distributional
    Reinforcement Learning"): every DQN option, and a network that takes a fraction tau
    (embedded as ReLU(W cos(pi i tau) + b), i = 0..63) and returns the tau-quantile of
    each action's return. The loss is the quantile Huber loss between N sampled online
    fractions and N' sampled target fractions; actions maximise the mean of K sampled
    quantiles, distorted by the risk measure (risk-neutral by default). C51's fields and
    ``loss`` are unused. The defaults are DQN's CartPole defaults with half its step
    size (2.5e-3), a Polyak-averaged target (tau 0.1 after every update, one per 16 env
    steps with 16 envs) in place of DQN's copy every 200 env steps, and fewer fractions
    (N = N' = 16, K = 8; the loss's cost grows with N x N' and every forward pass with
    the fractions' count). With the hard copy IQN's seeds more often fell away from a solved
    policy late in the run (benchmarks/defaults.py --algo iqn has both); the MinAtar and
    Atari presets take the paper's 64, 64, 32 and Dopamine's hard copies.

    Attributes:
      learning_rate: Adam step size (> 0), half of DQN's default.
      target_update_period: env steps between target updates (>= 1): every update.
      tau: the Polyak step of each target update, in (0, 1].
      num_tau_samples: N, online fractions per loss term (>= 1; the paper's 64).
      num_tau_prime_samples: N', target fractions per loss term (>= 1; the paper's 64).
      num_quantile_samples: K, fractions for acting and the double-Q selection (>= 1;
        the paper's 32). Greedy evaluation uses the K midpoints (2k + 1) / (2K), so it is
        deterministic.
      quantile_embedding_dim: cosines in the fraction's embedding (>= 1; 64).
      kappa: the Huber threshold of the quantile loss (> 0; 1).
      risk: the distortion beta of the acting fractions (Dabney et al.'s section 3.1;
        ``qlearn.core.quantile.distort``): "neutral" (beta(tau) = tau), "cvar" (eta tau:
        the mean of the lowest eta of returns, risk-averse), "wang"
        (Phi(Phi^-1(tau) + eta)), "pow" or "cpw" (Tversky & Kahneman's weighting).
      risk_eta: eta of the distortion (cvar: in (0, 1]; cpw: > 0; unused by neutral).
    """

    learning_rate: float = 2.5e-3
    target_update_period: int = 16
    tau: float = 0.1
    num_tau_samples: int = 16
    num_tau_prime_samples: int = 16
    num_quantile_samples: int = 8
    quantile_embedding_dim: int = 64
    kappa: float = 1.0
    risk: str = "neutral"
    risk_eta: float = 1.0

    @property
    def value_head(self) -> str:
        return "implicit_quantile"

    def validate(self) -> None:
        """DQN's checks, the quantile head's fields and the refused combinations."""
        super().validate()
        check_ints(self, ("num_tau_samples", "num_tau_prime_samples", "num_quantile_samples",
                          "quantile_embedding_dim"))
        check_positive(self, ("kappa",))
        check_choices(self, {"risk": RISK_DISTORTIONS})
        require(is_number(self.risk_eta) and abs(self.risk_eta) < float("inf"), "risk_eta",
                self.risk_eta, "must be a finite number")
        require(self.risk != "cvar" or 0 < self.risk_eta <= 1, "risk_eta", self.risk_eta,
                "must be in (0, 1] with risk cvar")
        require(self.risk != "cpw" or self.risk_eta > 0, "risk_eta", self.risk_eta,
                "must be > 0 with risk cpw")
