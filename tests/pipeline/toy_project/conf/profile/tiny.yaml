# @package _global_
numbers:
  count: 5
