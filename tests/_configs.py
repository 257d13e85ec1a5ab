"""TOML snippets shared by the tests' tiny studies."""

DESIGN_BOX = """
[uncertainty]   # the design-model box (without modal damping and gauge gain)
K_st = { min = 1.30, max = 1.992 }
m_link = { rel = 0.10 }
L_link = { min = 0.381, max = 0.440055 }
J_hub = { rel = 0.15 }
B_eq = { min = 0.002, max = 0.015 }
eta_m = { rel = 0.10 }
eta_g = { rel = 0.10 }
K_t = { rel = 0.10, tie = ["K_m"] }
R_m = { rel = 0.10 }
"""
"""The box of the robust-tuning issue (9 design parameters; the same Sobol samples as then)."""

NARROW_BOX = """
[uncertainty]
K_st = { rel = 0.02 }
modal_damping = { min = 0.01, max = 0.02 }
"""
"""K_st +-2 %, modal damping 1-2 % (4 corners): a tiny sampled-loop tune passes its check."""

TINY_WEIGHTED = (
    """
[loop]
model = "design"
n_modes = 1
[experiment]
duration_s = 1.0
"""
    + NARROW_BOX
    + """[tune]
objective = "weighted"
scenarios = 3
multistart = 0
holdout_samples = 8
max_iter = 30
jit = "off"
"""
)
"""A 3-scenario, 1 s study of the weighted objective on the design model in the narrow box
(VM, no multistart). Its loop that runs has one link mode (``loop.n_modes = 1``), on which
gains tuned on the one-mode design model pass the stability gate (on the 3-mode loop they are
spillover-unstable: tests/test_tune_cli.py, test_default_box_refuses_spillover_unstable_gains)."""

TINY_SPEC = (
    """
[experiment]
duration_s = 2.5
"""
    + NARROW_BOX
    + """[tune]
scenarios = 3
holdout_samples = 8
[spec]
horizon_s = 2.0
exchange_samples = 8
hifi_samples = 0
"""
)
"""A 3-scenario spec study on the sampled loop in the narrow box (8 pool, 8 hold-out)."""

TINY_SWEEPS = (
    '[study]\nkind = "paper_sweeps"\n[experiment]\nduration_s = 0.2\n'
    "[[case]]\nfigure = 2\nepsilon = 30.0\nc0 = 0.2\n"
)
"""A one-case paper_sweeps study (Fig. 2, 0.2 s); tests append or replace lines."""
