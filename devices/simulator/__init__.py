"""Ground-truth simulator of a tracked ToF scan of a robot cell.

scene (random cell per seed) -> path (hand-held camera trajectory) -> tof (ray-cast frames with noise)
-> tracker (250 Hz Lighthouse-like stream with faults) -> scan (writes a session and its truth).
"""
