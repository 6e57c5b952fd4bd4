"""What a dataset is: task specs, the MCAP episode format, the SQLite catalog, and what is read off them.

spec (task specs, TOML), episode (the episode file: writer, indexed reader, recovery), catalog (the append-only
SQLite catalog of episodes, reviews, label revisions, assignments and quality flags), stages (stage labels <->
boundaries), dataset (a directory of episodes with its catalog), curation (which episodes and labels an export or
training set takes), analysis (a trained model's per-episode attention files), assign (annotators' queues), quality
(per-episode quality flags), video and depth_codec (encodings for smaller files, issue 18), journal, atomic (durable
whole-file writes).
"""
