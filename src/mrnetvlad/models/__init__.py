"""mrnetvlad.models"""
