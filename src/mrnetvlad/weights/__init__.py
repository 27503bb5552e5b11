"""mrnetvlad.weights"""
