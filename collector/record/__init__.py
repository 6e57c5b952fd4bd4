"""Recording: sensors and robots behind small protocols, the threaded recorder, and the ways to drive it.

recorder (one thread per sensor, one writer per episode, drops and stalls counted), teleop (keyboard teleoperation
in a terminal), scripted (the simulator driven by its expert), devices (the simulator, synthetic sources and the
hardware backends), synthetic (the paper's sensor set from synthetic frames), simenv (what a task's simulator
accepts), clock (the one monotonic clock every stamp comes from).
"""
