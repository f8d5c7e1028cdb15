# YOLOv3-tiny-style detector for our scenes (written for this project): the YOLOv3-tiny
# backbone (conv + max-pool stack), half width for CPU speed, and a third detection scale at
# stride 8 because poles are only ~8 px wide at 640x480. Anchor-free ultralytics Detect head.
nc: 3 # (int) classes: peg, pole, tool
depth_multiple: 1.0 # (float) layer repeats multiple
width_multiple: 0.5 # (float) channel multiple

backbone:
  # [from, repeats, module, args]
  - [-1, 1, Conv, [16, 3, 1]] # 0
  - [-1, 1, nn.MaxPool2d, [2, 2, 0]] # 1 P1/2
  - [-1, 1, Conv, [32, 3, 1]] # 2
  - [-1, 1, nn.MaxPool2d, [2, 2, 0]] # 3 P2/4
  - [-1, 1, Conv, [64, 3, 1]] # 4
  - [-1, 1, nn.MaxPool2d, [2, 2, 0]] # 5 P3/8
  - [-1, 1, Conv, [128, 3, 1]] # 6 P3 features
  - [-1, 1, nn.MaxPool2d, [2, 2, 0]] # 7 P4/16
  - [-1, 1, Conv, [256, 3, 1]] # 8 P4 features
  - [-1, 1, nn.MaxPool2d, [2, 2, 0]] # 9 P5/32
  - [-1, 1, Conv, [512, 3, 1]] # 10
  - [-1, 1, nn.ZeroPad2d, [[0, 1, 0, 1]]] # 11
  - [-1, 1, nn.MaxPool2d, [2, 1, 0]] # 12

head:
  - [-1, 1, Conv, [1024, 3, 1]] # 13
  - [-1, 1, Conv, [256, 1, 1]] # 14
  - [-1, 1, Conv, [512, 3, 1]] # 15 P5 out
  - [-2, 1, Conv, [128, 1, 1]] # 16
  - [-1, 1, nn.Upsample, [None, 2, "nearest"]] # 17
  - [[-1, 8], 1, Concat, [1]] # 18 cat P4
  - [-1, 1, Conv, [256, 3, 1]] # 19 P4 out
  - [-1, 1, Conv, [64, 1, 1]] # 20
  - [-1, 1, nn.Upsample, [None, 2, "nearest"]] # 21
  - [[-1, 6], 1, Concat, [1]] # 22 cat P3
  - [-1, 1, Conv, [128, 3, 1]] # 23 P3 out
  - [[23, 19, 15], 1, Detect, [nc]] # Detect(P3, P4, P5)
