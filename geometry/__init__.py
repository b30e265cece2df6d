"""Generic maths below every package: gravity, quaternions and Euler angles. No frame of ours is
assumed here (mavlink_bridge/frames.py holds the wire <-> model conversions)."""
