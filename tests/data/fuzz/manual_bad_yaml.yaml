sensors: [unclosed
  - a: b
