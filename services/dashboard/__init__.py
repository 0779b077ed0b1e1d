"""`hgcr dashboard`: a live web page of a run, and a Foxglove WebSocket bridge of its channels."""
