"""Roads: the composite reference line (Frenet frame) and the road around it
(:mod:`~safe_tube_env.road.reference_line`), and road maps from CommonRoad files
(:mod:`~safe_tube_env.road.commonroad`). Below prediction and planning; imports no gymnasium.
"""
