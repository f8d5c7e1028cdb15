# Visible-mask pieces and box fill of tool tips touching another class vs clear (seed 9750); run from the repository root: python results/tool_tips_s45/mask_pieces.py
import json, numpy as np, cv2, sys
sys.path.insert(0, '.')
from pycocotools import mask as mu
from common.boxes import xywh_to_xyxy
from evaluation.fp_rates import touching_other_class
ds='out/datasets/single_9750'
coco=json.load(open(ds+'/annotations/test.json'))
by={}
for a in coco['annotations']: by.setdefault(a['image_id'],[]).append(a)
res={True:[],False:[]}
for iid, anns in by.items():
    t=touching_other_class(xywh_to_xyxy([a['bbox'] for a in anns]), np.array([a['category_id'] for a in anns]))
    for a,tt in zip(anns,t):
        if a['category_id']!=3: continue
        seg=a['segmentation']
        if isinstance(seg.get('counts'),str): seg={**seg,'counts':seg['counts'].encode()}
        m=mu.decode(seg).astype(np.uint8)
        n,lab,stats,_=cv2.connectedComponentsWithStats(m,connectivity=8)
        areas=sorted(stats[1:,4],reverse=True)
        x,y,w,h=a['bbox']
        fill=m.sum()/max(w*h,1)
        res[bool(tt)].append((n-1, areas[0]/max(sum(areas),1), fill, a['area']))
for k,v in res.items():
    v=np.array(v,float)
    print('touching' if k else 'clear', len(v), 'components median/mean', np.median(v[:,0]), v[:,0].mean().round(2), '>1 comp share', (v[:,0]>1).mean().round(2), 'largest comp share median', np.median(v[:,1]).round(2), 'box fill median', np.median(v[:,2]).round(2), 'area median', np.median(v[:,3]))
