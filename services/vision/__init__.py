"""Vision service: object pose from the ArUco markers of the eye-in-hand camera (Sec. 3.1)."""
