"""Formats in and out of a dataset: episode copies as MCAP with their labels (mcap_copy) and LeRobotDataset v3.0
(lerobot). Each takes the same curation options as a training set."""
