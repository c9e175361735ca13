"""Measurement decoding from messages, the output contract, bag reading and writing."""
