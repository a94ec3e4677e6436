"""Tracking: Kalman and IMM filters (thesis 3.8), association, the tracker without identities."""
