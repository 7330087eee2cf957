"""Host side of the NeRF: the field's parameters and passes, training, rendering."""
