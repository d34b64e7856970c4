"""The HeteroGCN model (section V), pure Flax linen modules over padded graph batches."""
