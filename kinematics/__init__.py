"""Pure numerical kinematics of modular parallel robots (local POE, chapter 4).

No I/O beyond package data, no imports from service/, workers/ or clients/.
"""
