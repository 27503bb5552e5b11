"""mrnetvlad.retrieval"""
