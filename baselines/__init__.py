"""Baselines for comparison on the same scenarios, each meeting formation_env.evaluation.Controller:
:mod:`baselines.nominal` (local LQR), :mod:`baselines.dmpc` (cooperative NMPC, CasADi), :mod:`baselines.cbf`
(CBF-QP filter, OSQP), :mod:`baselines.ppo` (shaped-cost PPO, SB3), :mod:`baselines.shaped_ac` (SL-DMPC without
its barrier structure) and :mod:`baselines.compare` (``sldmpc compare``). Import the submodule you need: the
heavy dependencies (torch, CasADi) load only then.
"""
