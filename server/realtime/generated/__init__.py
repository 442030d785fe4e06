"""Generated code: rewritten by its generator (see each module's first line), never edited by hand."""
