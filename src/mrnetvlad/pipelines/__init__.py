"""mrnetvlad.pipelines"""
