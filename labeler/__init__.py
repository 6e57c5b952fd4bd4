"""Stage labels from rules, from an LLM and from change points, each scored against a reference.

Layout: stages (boundaries <-> per-step labels), runs (run-length `[action*num, ...]` text), rules (the spec's rule
sets, vectorised), prompt (the LLM prompt and answer checks), backends (OpenAI-compatible, Anthropic, SmolLM2 in
process), llm (ask, retry with the error, fall back to rules flagged; cache, usage, cost), changepoint (ruptures),
evaluate (frame accuracy, segmental F1, Edit, boundary errors), agreement (annotators against each other and against
the sources, with a heatmap picture), store (episode selection and revision appends), cli (`msbot label`).
Data is read and written only through collector.
"""
