# MS-YOLO at the paper's effective n scale: MobileNetV4-Conv-Small trunk, YOLOv8 PAN neck with
# C2f_SHViT in all four C2f positions, YOLOv8 Segment head (32 masks). Built by models/msyolo.py
# (trunk channels are literal; neck widths scale by width_multiple like YOLOv8).
nc: 6
depth_multiple: 0.33
width_multiple: 0.25
names: {0: door, 1: rubbish_bin, 2: bench, 3: fire_extinguisher, 4: fire_hydrant, 5: evacuation_box}

backbone:
  # [from, repeats, module, args]
  - [-1, 1, MNV4Stem, [32]]    # 0  stem 3x3/2 + stage 1: stride 4, 32 ch
  - [-1, 1, MNV4Stage2, [64]]  # 1  stride 8, 64 ch (P3)
  - [-1, 1, MNV4Stage3, [96]]  # 2  stride 16, 96 ch (P4)
  - [-1, 1, MNV4Stage4, [128]] # 3  stride 32, 128 ch (P5)
  - [-1, 1, SPPF, [128, 5]]    # 4  -> 32 ch at n

head:
  - [-1, 1, nn.Upsample, [None, 2, nearest]]
  - [[-1, 2], 1, Concat, [1]]   # cat trunk P4
  - [-1, 3, C2f_SHViT, [128]]   # 7  -> 32
  - [-1, 1, nn.Upsample, [None, 2, nearest]]
  - [[-1, 1], 1, Concat, [1]]   # cat trunk P3
  - [-1, 3, C2f_SHViT, [128]]   # 10 P3/8 -> 32
  - [-1, 1, Conv, [128, 3, 2]]
  - [[-1, 7], 1, Concat, [1]]
  - [-1, 3, C2f_SHViT, [256]]   # 13 P4/16 -> 64
  - [-1, 1, Conv, [256, 3, 2]]
  - [[-1, 4], 1, Concat, [1]]   # cat SPPF
  - [-1, 3, C2f_SHViT, [384]]   # 16 P5/32 -> 96
  - [[10, 13, 16], 1, Segment, [nc, 32, 256]]  # 17 prototypes 64 at n
