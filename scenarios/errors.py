"""The scenarios' error (light to import: a process that only validates input loads no kernels)."""


class ScenarioError(ValueError):
    """A bad scenario file, model or override: names the key, the value and what is allowed."""
