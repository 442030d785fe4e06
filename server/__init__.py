"""Server side: the realtime worker (owns a device and a law), the REST API and store, and the
viser dashboard, on top of ``sim`` (the sampled-mode plant), the law interface of
``controllers.base`` and the gain schemas (``GainSchema.model`` for REST,
``GainSchema.describe`` for sliders)."""
