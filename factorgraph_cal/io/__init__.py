"""Files: the session model, reader and writer, typed tables, outputs that are ours (atomic), results.json."""
