"""mrnetvlad.evaluation"""
