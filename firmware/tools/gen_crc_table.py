"""Write src/crc_table.inc: the CRC-16/CCITT-FALSE table (poly 0x1021) of proto.c.

t[i] = i << 8 shifted through 8 rounds of (c << 1) ^ (0x1021 if the top bit was set).
Usage: python3 tools/gen_crc_table.py > src/crc_table.inc
"""

table = []
for i in range(256):
    c = i << 8
    for _ in range(8):
        c = ((c << 1) ^ 0x1021) if c & 0x8000 else (c << 1)
        c &= 0xFFFF
    table.append(c)
print('/* CRC-16/CCITT-FALSE table, poly 0x1021 (generated; see proto.c). */')
for j in range(0, 256, 8):
    print(', '.join(f'0x{v:04X}' for v in table[j : j + 8]) + ',')
