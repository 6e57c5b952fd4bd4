"""Training sets, MS-Bot and its baselines, closed-loop evaluation and LeRobot export."""
