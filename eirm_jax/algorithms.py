"""The methods of the paper (Sec. III-B) and its ablations (Fig. 9) as one table.

Every property that depends on the algorithm is read from `ALGORITHMS`; nothing else in the
package decodes an algorithm's name. Read it beside the paper:

| name        | paper            | world model | PL terms (eq. 21-24)    | constraint signal      | shield | real share |
|-------------|------------------|-------------|-------------------------|------------------------|--------|------------|
| sac         | SAC              | no          | -                       | none                   | no     | 1.0        |
| sac_lag     | SAC-Lag          | no          | -                       | env cost c             | no     | 1.0        |
| mbpo        | MBPO (w/o EIRM)  | yes         | -                       | none                   | no     | 0.9        |
| smbpo       | SMBPO            | yes         | epistemic               | PL risk + c (eq. 25)   | opt.   | 1.0        |
| eirm        | EIRM-RL          | yes         | bias, noise, epistemic  | EIRM (eq. 25)          | yes    | 1.0        |
| eirm_wo_nu  | EIRM-RL w/o NU   | yes         | bias, epistemic         | EIRM (eq. 25)          | yes    | 1.0        |
| eirm_wo_eu  | EIRM-RL w/o EU   | yes         | bias, noise             | EIRM (eq. 25)          | yes    | 1.0        |

"real share" is the default share of real transitions in an actor-critic batch (NOTES.md item
13: mbpo keeps a tenth of each batch synthetic, the mix that learned best of those measured; the
others train on real transitions only). MPC-CBF, the paper's non-learning baseline, is not a
training algorithm: it is `eirm_jax.mpc_cbf` (`python -m eirm_jax.evaluate --controller
mpc_cbf`).
"""

from __future__ import annotations

import dataclasses

from eirm_jax.errors import invalid


@dataclasses.dataclass(frozen=True)
class Algorithm:
    """What one method is made of (the columns of the table above)."""

    name: str
    paper_name: str
    world_model: bool
    """Trains the world-model ensemble (model-based; the monitor needs it)."""
    bias_term: bool
    """Eq. 21's sigma_bias^2 in the protection level."""
    noise_term: bool
    """Eq. 22's sigma_noise^2 in the protection level."""
    epistemic_term: bool
    """Eq. 23-24's sigma_epist^2 in the protection level."""
    constraint: str
    """"none", "env_cost" (the rangefinder's c, Lagrangian) or "risk" (eq. 25 on the PL terms
    above and c, Lagrangian)."""
    shield_default: bool
    """The runtime shield is on unless --shield says otherwise."""
    shield_allowed: bool
    """--shield may turn it on (it needs the monitor and a constraint)."""
    real_ratio: float
    """Default share of real transitions in an actor-critic batch."""

    @property
    def constrained(self) -> bool:
        return self.constraint != "none"

    @property
    def uses_monitor(self) -> bool:
        """The integrity monitor (PL, EIRM) runs for the executed actions."""
        return self.world_model


def _a(name, paper_name, world_model, terms, constraint, shield, real_ratio):
    bias, noise, epistemic = (t in terms for t in ("bias", "noise", "epistemic"))
    return Algorithm(name, paper_name, world_model, bias, noise, epistemic, constraint,
                     shield_default=shield == "yes", shield_allowed=shield in ("yes", "opt"),
                     real_ratio=real_ratio)


ALGORITHMS: dict[str, Algorithm] = {a.name: a for a in (
    _a("sac", "SAC", False, (), "none", "no", 1.0),
    _a("sac_lag", "SAC-Lag", False, (), "env_cost", "no", 1.0),
    _a("mbpo", "MBPO (w/o EIRM)", True, (), "none", "no", 0.9),
    _a("smbpo", "SMBPO", True, ("epistemic",), "risk", "opt", 1.0),
    _a("eirm", "EIRM-RL", True, ("bias", "noise", "epistemic"), "risk", "yes", 1.0),
    _a("eirm_wo_nu", "EIRM-RL w/o NU", True, ("bias", "epistemic"), "risk", "yes", 1.0),
    _a("eirm_wo_eu", "EIRM-RL w/o EU", True, ("bias", "noise"), "risk", "yes", 1.0),
)}
NAMES = tuple(ALGORITHMS)


def algorithm(name: str) -> Algorithm:
    if name not in ALGORITHMS:
        raise invalid("--algo", name, ", ".join(NAMES))
    return ALGORITHMS[name]
