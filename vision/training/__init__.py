"""Training the vision models and installing their weights (``asap train ...``). Apart from
inference: ``pipeline/`` (the loop) and the inference modules never import it."""
