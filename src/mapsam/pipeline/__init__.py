"""The whole loop on recorded scenes: segment -> integrate -> render -> refine -> evaluate."""
