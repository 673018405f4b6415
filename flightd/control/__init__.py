"""Pure control math: σ (eqs. 2–4), position control (eq. 5, 13–15), attitude control (eq. 16)."""
