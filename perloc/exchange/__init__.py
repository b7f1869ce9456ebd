"""Exchange with the field's tools: VPR-methods-evaluation (VME) folders and hloc's files."""
