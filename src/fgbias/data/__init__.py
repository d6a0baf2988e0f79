"""Package data: spectra, templates, presets and embedded test cases (see PROVENANCE.md)."""
