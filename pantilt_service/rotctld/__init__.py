"""The rotator door: hamlib's rotctld protocol steering one head (spec section 14)."""
