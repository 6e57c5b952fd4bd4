"""What a dataset is: task specs, the MCAP episode format, the SQLite catalog, and what is read off them.

spec (task specs, TOML), episode (the episode file: writer, indexed reader, recovery), catalog (the append-only
SQLite catalog of episodes, reviews and label revisions), dataset (a directory of episodes with its catalog),
curation (which episodes and labels an export or training set takes), analysis (a trained model's per-episode
attention files), assign (annotators' queues), atomic (durable whole-file writes).
"""
