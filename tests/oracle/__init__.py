"""Reference forms of the control cycle's pure core, kept as test oracles.

Copies of ``bridge.core``'s estimator, target estimator, path generator, arm model, arm IK,
relative kinematics and small linear algebra as they were before the cycle was restructured for
speed (straightforward forms whose tests of the laws pass). The equivalence tests run the production modules and these
side by side on the same random inputs and compare within stated tolerances. Not imported by
production code.
"""
