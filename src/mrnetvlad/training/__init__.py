"""mrnetvlad.training"""
