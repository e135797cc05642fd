"""Pieces several test modules share (imported as ``helpers.<module>``: pytest puts tests/ on
sys.path, and so does running a test file as a script). Test code only: no product code here."""
