"""Surgeme recognition from the operator's tool kinematics (issue 17): recordings, models, the send rule."""
