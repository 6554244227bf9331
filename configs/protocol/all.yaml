# @package _global_
# Every row of Table I, the two scleral-force studies and the wider drifts, each composed with
# its own eye and drift; outputs go to output_dir/<row>/ and a combined output_dir/report.md.
protocol:
  name: all
  rows: []        # empty = all of retnav.nav.config.ALL_PROTOCOLS
output_dir: data/navigate/all
