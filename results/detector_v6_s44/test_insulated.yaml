tools:
  p_insulated_shaft: 0.9            # a dark insulated shaft, metal wrist and jaws (else all metal)
