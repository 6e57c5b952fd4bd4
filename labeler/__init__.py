"""Stage labels from rules, from an LLM and from change points, each scored against a reference."""
