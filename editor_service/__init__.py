"""The editor service: prompt, VLM backends, response parsing, post-processing, edit store."""
