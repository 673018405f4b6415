"""Quaternions ([w, x, y, z]) and the frames module (ENU/FLU inside, NED/FRD at MAVLink)."""
