"""Training configs (``configs/g1.py``) and the helpers that parse command-line values
and set dotted keys."""


def parse_value(text: str):
    """A command-line value: the Python literal it spells (``0.25``, ``(32, 64)``,
    ``True``), else the string itself."""
    import ast

    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def set_dotted(cfg, overrides: dict, label: str = "override"):
    """``cfg`` (an ``ml_collections.ConfigDict``, unlocked while it is set) with each
    dotted key of ``overrides`` set to its value; a key or section ``cfg`` does not
    have is a ``KeyError`` naming it (``label`` starts the message), never added."""
    with cfg.unlocked():
        for key, value in overrides.items():
            node = cfg
            *path, leaf = key.split(".")
            for p in path:
                if p not in node or not hasattr(node[p], "unlocked"):
                    raise KeyError(f"{label} {key!r}: no config section {p!r}")
                node = node[p]
            if leaf not in node:
                raise KeyError(f"{label} {key!r}: no config field {leaf!r}")
            node[leaf] = value
    return cfg
