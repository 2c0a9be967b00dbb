"""lfh_casadi: Learning from Haptics with a CasADi CBF-QP and a bilevel Ipopt fit."""
