"""The parsing pipeline: part trees and geometry, edge and region models, parse maps and colour
models, the iterative parser, checkpoints and the shipped models."""
