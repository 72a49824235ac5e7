"""Task-driven image enhancement (Lee et al.): enhancement networks (``enhance.models``), their
cost in the paper's convention (``enhance.cost``), and training / evaluation around them."""
