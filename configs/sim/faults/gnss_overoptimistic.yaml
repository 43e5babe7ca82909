# GNSS fixes whose reported covariance is smaller than their true error (reported std = true std
# / factor), as receivers do in urban canyons. Severity sets the factor.
base: realistic
gnss:
  overoptimistic:
    count: 2                  # intervals per trial
    duration_s: [10.0, 30.0]  # s
    factor: [4.0, 6.0]        # true std / reported std
severities:
  low: {gnss: {overoptimistic: {factor: [2.0, 3.0]}}}
  high: {gnss: {overoptimistic: {factor: [8.0, 12.0]}}}
