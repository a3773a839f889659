"""Demo: the generated TartanAir-layout scenes and `come-quickstart`, the pipeline on the embedded default."""
